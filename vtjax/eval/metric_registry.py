"""Every score an evaluation reports, once: its name in the reports, its labels, unit and
direction. Scores, reports, attribution, TensorBoard and the suite read this table; a new
score is one entry here and its formula in `vtjax.eval.scores` (docs/architecture.md)."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Metric:
    name: str  # the key in metrics.json, attribution.json and the suite's groups
    label: str  # the short column header of the printed tables
    title: str  # the name in the suite's tables and plots
    higher_is_better: bool
    unit: str = ""  # "" for scores on the [0, 1] pixel scale (or without a unit)
    digits: int = 4  # decimals in the printed tables
    region: str = ""  # "inside" / "outside" the occluded box; "" for the whole frame
    in_table: bool = True  # a column of the table evaluate.py prints


def _region(base: Metric, region: str, label: str, in_table: bool = True) -> Metric:
    return dataclasses.replace(
        base,
        name=f"{base.name}_{region}",
        label=f"{base.label} {label}",
        title=f"{base.title} {region} the box",
        region=region,
        in_table=in_table,
    )


MAE = Metric("mae", "MAE", "MAE", higher_is_better=False)
MAE_MOVING = Metric("mae_moving", "moving MAE", "moving-region MAE", higher_is_better=False)
SSIM = Metric("ssim", "SSIM", "SSIM", higher_is_better=True)
PSNR = Metric("psnr", "PSNR", "PSNR", higher_is_better=True, unit="dB", digits=2)

WHOLE_FRAME = (MAE, MAE_MOVING, SSIM, PSNR)
REGIONS = tuple(
    _region(base, region, label, in_table=base is not PSNR)
    for base in (MAE, SSIM, PSNR)
    for region, label in (("inside", "in"), ("outside", "out"))
)
METRICS = {metric.name: metric for metric in (*WHOLE_FRAME, *REGIONS)}


def label(name: str) -> str:
    """The short label of a score (the name itself for a score outside the table)."""
    return METRICS[name].label if name in METRICS else name


def title(name: str) -> str:
    """The long name of a score (the name itself for a score outside the table)."""
    return METRICS[name].title if name in METRICS else name


def higher_is_better(name: str) -> bool:
    """Whether more is better for a score (False for a score outside the table)."""
    return name in METRICS and METRICS[name].higher_is_better
