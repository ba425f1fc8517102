"""Markdown rows shaped like the paper's result tables (section 5).

Owns the column layout of each table, so that a printed row can be pasted under the paper's:
Table 1 (KITTI Eigen depth: Dataset, Model Size, five metrics), Table 2 (Cityscapes depth: Dataset,
five metrics), Table 3 (KITTI flow: Size, EPE, ER %), the Sintel table (EPE) and the pose table (ATE
per sequence). The paper prints delta < 1.25 only; the other two deltas are in the JSON. Where
object maps exist, the KITTI flow 2015 benchmark's own layout is printed too: Fl-bg, Fl-fg, Fl-all
(and EPE) over all and over non-occluded pixels.
With depth scaled by the camera height, the fitted factors: their spread and one row per image.
"""

from typing import Dict, List, Optional, Sequence

TABLES = ("kitti_depth", "cityscapes_depth", "kitti_flow", "kitti_2015_flow", "sintel_flow", "pose")

_DEPTH_COLUMNS = (
    ("abs_rel", "Abs Rel ↓"),
    ("sq_rel", "Sq Rel ↓"),
    ("rmse", "RMSE ↓"),
    ("rmse_log", "RMSE log ↓"),
    ("a1", "Acc (δ < 1.25) ↑"),
)


def format_model_size(num_parameters: Optional[int]) -> str:
    """`8.4M` for 8_400_000 trainable parameters, `-` when unknown (as the paper's Table 1 writes
    it)."""
    return "-" if num_parameters is None else f"{num_parameters / 1e6:.1f}M"


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _header(names: Sequence[str]) -> List[str]:
    return [_row(names), _row(["---"] + [":---:"] * (len(names) - 1))]


def depth_table(
    metrics: Dict[str, float],
    name: str,
    train_data: str = "-",
    num_parameters: Optional[int] = None,
    cityscapes: bool = False,
) -> str:
    """Header and one row of Table 1 (KITTI) or, with `cityscapes`, Table 2 (no model-size
    column)."""
    names = (
        ["", "Dataset"]
        + ([] if cityscapes else ["Model Size"])
        + [title for _, title in _DEPTH_COLUMNS]
    )
    cells = [name, train_data] + ([] if cityscapes else [format_model_size(num_parameters)])
    cells += [f"{metrics[key]:.3f}" for key, _ in _DEPTH_COLUMNS]
    return "\n".join(_header(names) + [_row(cells)])


def kitti_flow_table(
    metrics: Dict[str, float], name: str, num_parameters: Optional[int] = None
) -> str:
    """Header and row(s) of Table 3; a second row `<name> (noc)` when the `_noc` metrics are
    present."""
    lines = _header(["", "Size", "EPE ↓", "ER (%) ↓"])
    lines.append(
        _row(
            [
                name,
                format_model_size(num_parameters),
                f"{metrics['epe']:.2f}",
                f"{metrics['fl']:.2f}",
            ]
        )
    )
    if "epe_noc" in metrics:
        lines.append(
            _row(
                [
                    f"{name} (noc)",
                    format_model_size(num_parameters),
                    f"{metrics['epe_noc']:.2f}",
                    f"{metrics['fl_noc']:.2f}",
                ]
            )
        )
    return "\n".join(lines)


def kitti_2015_flow_table(metrics: Dict[str, float], name: str) -> str:
    """Header and rows in the KITTI flow 2015 benchmark's layout: Fl-bg, Fl-fg, Fl-all (%), EPE, EPE
    on objects.

    One row over all pixels (`flow_occ`) and, when the `_noc` metrics are present, one over
    non-occluded pixels (`flow_noc`); a region no image had pixels of prints `-`.
    """
    columns = ("fl_bg", "fl_fg", "fl", "epe", "epe_fg")
    lines = _header([name, "Fl-bg (%) ↓", "Fl-fg (%) ↓", "Fl-all (%) ↓", "EPE ↓", "EPE fg ↓"])
    for label, suffix in (("All pixels", ""), ("Non-occluded pixels", "_noc")):
        if "epe" + suffix not in metrics:
            continue
        values = [metrics.get(key + suffix) for key in columns]
        lines.append(_row([label] + ["-" if value is None else f"{value:.2f}" for value in values]))
    return "\n".join(lines)


def sintel_flow_table(metrics: Dict[str, float], name: str) -> str:
    """Header and one row of the Sintel table (EPE only)."""
    return "\n".join(_header(["", "EPE ↓"]) + [_row([name, f"{metrics['epe']:.2f}"])])


def pose_table(per_sequence: Dict[str, Dict[str, float]], name: str) -> str:
    """Header and one row of the pose table: one `mean ± std` ATE column per sequence (e.g.
    `Seq 09`)."""
    columns = list(per_sequence)
    cells = [name] + [
        f"{per_sequence[c]['ate_mean']:.3f} ± {per_sequence[c]['ate_std']:.3f}" for c in columns
    ]
    return "\n".join(_header([""] + columns) + [_row(cells)])


def scale_table(report: Dict[str, object]) -> str:
    """The camera-height scaling of a depth evaluation (`DepthEvaluator.scale_report`): spread, then
    one row per image.

    A line with the camera height, the median factor and its spread (90th over 10th percentile, std
    over mean) and the failed fits (named, with their errors: they are left out of the means), then
    the per-image table: image, factor, inlier share of the ground plane, its tilt from the camera's
    down axis.
    """
    fits, failed = report["scale_per_image"], report["scale_fit_failed"]
    lines = [
        f"scaled to metres by the camera height {report['camera_height_m']:g} m (ground plane fitted to each "
        f"prediction): {len(fits)} fit(s), {report['scale_fit_failures']} failed"
        + (" and left out of the means" if failed else "")
    ]
    if fits:
        lines[0] += (
            f"; scale median {report['scale_median']:.4g}, p90/p10 {report['scale_p90_over_p10']:.3f}, "
            f"std/mean {report['scale_std_over_mean']:.3f}"
        )
    lines += [f"fit failed: {entry['image']}: {entry['error']}" for entry in failed]
    lines += [""] + _header(["image", "scale", "inlier share", "tilt (deg)"])
    lines += [
        _row(
            [
                entry["image"],
                f"{entry['scale']:.4g}",
                f"{entry['inlier_share']:.2f}",
                f"{entry['tilt_deg']:.2f}",
            ]
        )
        for entry in fits
    ]
    return "\n".join(lines)
