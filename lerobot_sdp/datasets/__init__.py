"""Datasets: the Push-T converter (``lerobot-sdp-convert-pusht``) and writing a dataset through a staging folder."""
