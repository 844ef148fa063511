"""Price an ``energy.json`` of ``lerobot-sdp-energy`` as SDP now computes its condition.

    python -m benchmarks.research.reprice_energy_report benchmarks/results/energy/sdp_pusht_keypoints.json \\
        --figures benchmarks/results/energy

Without autograd, ``SpikingConditionalUnet1d.condition`` reads the diffusion-step terms of the
condition's Linears (the step MLP, the FiLM linears, the condition skip) from a table and
computes their observation terms once per action chunk. A report measured while they ran at
every denoising step keeps its per-layer counts: the rows of those Linears leave the per-step
sums, and their observation columns (``global_cond_dim / (embed_dim + global_cond_dim)`` of each
row's MACs) join the chunk, for SDP and for the ANN twin alike. The SOPs, measured on the
trained checkpoint, do not change. The file gets the new totals, keeps the old ones as
``totals_condition_every_step`` and records ``reprice_provenance``; ``--figures`` redraws the
report's figures.
"""

import argparse
import json
from pathlib import Path

from benchmarks.common import provenance
from lerobot_sdp.energy import EnergyReport, LayerCount
from lerobot_sdp.energy.figures import save_figures


def is_condition(name: str) -> bool:
    return name.startswith("diffusion_step_encoder.") or name.endswith(
        (".film.1", ".cond_encoder.1", "decoder.condition_skip")
    )


def reprice(record: dict, embed_dim: int, global_cond_dim: int) -> EnergyReport:
    share = global_cond_dim / (embed_dim + global_cond_dim)

    def split(rows):
        rows = [LayerCount(**r) for r in rows]
        condition = sum(r.macs * share for r in rows if is_condition(r.name) and "step_encoder" not in r.name)
        return [r for r in rows if not is_condition(r.name)], condition

    snn_layers, snn_condition = split(record["snn_layers"])
    ann_layers, ann_condition = split(record["ann_layers"])
    totals = record.get("totals_condition_every_step", record["totals"])
    return EnergyReport(
        preset=record["preset"],
        e_ac_pj=record["e_ac_pJ"],
        e_mac_pj=record["e_mac_pJ"],
        snn_timesteps=record["snn_timesteps"],
        num_inference_steps=totals["per_action_chunk"]["num_inference_steps"],
        n_samples=record["n_samples"],
        snn_layers=snn_layers,
        ann_layers=ann_layers,
        encoder_macs_per_chunk=0.0,  # image reports are refused in main()
        condition_macs_per_chunk=snn_condition,
        ann_condition_macs_per_chunk=ann_condition,
        thresholds=record["thresholds"],
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("reports", nargs="+", type=Path)
    parser.add_argument("--embed-dim", type=int, default=128, help="diffusion_step_embed_dim")
    parser.add_argument("--global-cond-dim", type=int, default=36, help="Push-T keypoints: 2 x (2 + 16)")
    parser.add_argument("--figures", type=Path, help="folder to redraw the first report's figures into")
    args = parser.parse_args()
    for i, path in enumerate(args.reports):
        record = json.loads(path.read_text())
        if record["totals"]["per_action_chunk"]["observation_encoder_uJ"]:
            raise SystemExit(f"{path}: an image policy's report; its encoder share is not in the file's rows")
        report = reprice(record, args.embed_dim, args.global_cond_dim)
        record.setdefault("totals_condition_every_step", record["totals"])
        new = report.to_dict()
        record.update(totals=new["totals"], snn_layers=new["snn_layers"], ann_layers=new["ann_layers"])
        record["reprice_provenance"] = provenance()
        path.write_text(json.dumps(record, indent=2))
        print(f"{path}\n{report.table()}\n")
        if args.figures and i == 0:
            print("\n".join(map(str, save_figures(report, args.figures))))


if __name__ == "__main__":
    main()
