"""The energy report's figures: firing rate and threshold spread per layer (Fig. 5-6), ANN against
SNN (Fig. 9), and where the whole policy's energy per chunk goes."""

from pathlib import Path

from lerobot_sdp.energy.report import EnergyReport


def _short(name: str) -> str:
    return name.replace("down_modules", "down").replace("up_modules", "up").replace("mid_modules", "mid")


def save_figures(report: EnergyReport, out_dir: Path) -> list[Path]:
    """Firing rate per layer, threshold distribution per layer (Fig. 5-6), ANN vs SNN (Fig. 9), and
    the whole policy's chunk (encoder, denoiser, refiner, condition) at fp32 and int8."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    spike_rows = [r for r in report.snn_layers if r.kind == "spike"]

    fig, ax = plt.subplots(figsize=(12, 4.5))
    steps = len(spike_rows[0].firing_rate_per_timestep) if spike_rows else report.snn_timesteps
    width = 0.8 / steps
    for t in range(steps):
        ax.bar(
            [i + t * width for i in range(len(spike_rows))],
            [r.firing_rate_per_timestep[t] for r in spike_rows],
            width=width,
            label=f"t = {t + 1}",
        )
    ax.set_xticks([i + 0.4 - width / 2 for i in range(len(spike_rows))])
    ax.set_xticklabels([_short(r.name) for r in spike_rows], rotation=75, fontsize=7)
    ax.set_ylabel("input firing rate psi")
    ax.set_title("Firing rate of the spikes entering each layer, per SNN timestep")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "firing_rates.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(12, 4.5))
    names = list(report.thresholds)
    ax.boxplot([report.thresholds[n] for n in names], showfliers=True)
    ax.set_xticks(range(1, len(names) + 1))
    ax.set_xticklabels([_short(n) for n in names], rotation=75, fontsize=7)
    ax.set_ylabel("membrane threshold theta_c")
    ax.set_title("Per-channel LIF thresholds of each layer (LCMT)")
    fig.tight_layout()
    paths.append(out_dir / "thresholds.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    step = report.totals()["per_denoising_step"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 4))
    ax1.bar(
        ["ANN MACs", "SNN SOPs", "SNN float MACs"],
        [step["ann_macs"], step["sops"], step["snn_float_macs"]],
        color=["tab:gray", "tab:orange", "tab:blue"],
    )
    ax1.set_ylabel("operations per denoising step")
    ax1.set_title("(a) Number of operations")
    ax2.bar(["ANN", "SNN"], [step["energy_ann_uJ"], step["energy_snn_uJ"]], color=["tab:gray", "tab:orange"])
    ax2.set_ylabel("energy per denoising step (uJ)")
    ax2.set_title(f"(b) Energy, {report.preset}: -{step['reduction_pct']:.1f}%")
    fig.tight_layout()
    paths.append(out_dir / "energy.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    whole = report.whole_policy()
    parts = {"observation encoder": "tab:green", "denoiser": "tab:orange", "refiner": "tab:purple"}
    parts["condition"] = "tab:blue"
    fig, axes = plt.subplots(1, len(whole), figsize=(4.5 * len(whole), 4), squeeze=False)
    axes = axes[0]  # one pricing when the report's is int8 already
    for ax, (preset, policies) in zip(axes, whole.items(), strict=True):
        for i, uj in enumerate(policies.values()):
            bottom = 0.0
            for part, color in parts.items():
                ax.bar(i, uj[part], 0.6, bottom=bottom, color=color, label=part if i == 0 else None)
                bottom += uj[part]
            ax.text(i, bottom, f"{uj['total']:.3g} uJ", ha="center", va="bottom", fontsize=9)
        ax.set_xticks(range(len(policies)), list(policies))
        ax.set_ylim(0, 1.15 * max(p["total"] for p in policies.values()))
        ax.set_ylabel("uJ per action chunk")
        ax.set_title(f"{preset}, {report.num_inference_steps} denoising steps")
    axes[0].legend(fontsize=8, loc="upper left")
    fig.suptitle(
        "Where the whole policy's energy per chunk goes (arithmetic only, no memory traffic)", fontsize=10
    )
    fig.tight_layout()
    paths.append(out_dir / "whole_policy.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths
