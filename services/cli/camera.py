"""`bellabot camera ...`: calibrate the head camera from chessboard images, or emulate them."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import cv2
import typer

from bellabot.common.devices.camera.calibrate import (
    DEFAULT_MIN_VIEWS,
    CalibrationError,
    calibrate_from_images,
)
from bellabot.common.devices.camera.intrinsics import (
    Intrinsics,
    IntrinsicsFileError,
    default_intrinsics,
    load_intrinsics,
    save_intrinsics,
)
from bellabot.common.devices.camera.render import render_chessboard_views

logger = logging.getLogger("bellabot.camera")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
TRUTH_FILE = "truth-intrinsics.json"

app = typer.Typer(
    help="Head camera: chessboard calibration and emulated calibration views.",
    no_args_is_help=True,
)


def _pattern(text: str) -> str:
    """Validate COLSxROWS (inner corners) at parse time so the error names --pattern."""
    parse_pattern(text)
    return text


def parse_pattern(text: str) -> tuple[int, int]:
    """'9x6' -> (9, 6): inner corners per row, per column."""
    columns, separator, rows = text.lower().partition("x")
    if not (separator and columns.isdigit() and rows.isdigit()):
        raise typer.BadParameter(f"expected COLSxROWS of inner corners like 9x6, got {text!r}")
    if int(columns) < 2 or int(rows) < 2:
        raise typer.BadParameter(f"needs at least 2x2 inner corners, got {text!r}")
    return int(columns), int(rows)


def _positive(value: float) -> float:
    if value <= 0:
        raise typer.BadParameter(f"must be positive, got {value}")
    return value


PatternOption = Annotated[
    str, typer.Option("--pattern", callback=_pattern, help="Inner corners, COLSxROWS.")
]
SquareOption = Annotated[
    float, typer.Option("--square-mm", callback=_positive, help="Chessboard square side (mm).")
]


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(1)


@app.command()
def calibrate(
    images: Annotated[
        Path,
        typer.Option("--images", exists=True, file_okay=False, help="Folder of chessboard photos."),
    ],
    out: Annotated[Path, typer.Option("--out", dir_okay=False, help="Intrinsics file to write.")],
    pattern: PatternOption = "9x6",
    square_mm: SquareOption = 20.0,
    min_views: Annotated[
        int, typer.Option("--min-views", min=3, help="Fewest usable views to accept.")
    ] = DEFAULT_MIN_VIEWS,
) -> None:
    """Calibrate intrinsics from every image in a folder and write them as JSON."""
    paths = sorted(path for path in images.iterdir() if path.suffix.lower() in IMAGE_SUFFIXES)
    views = []
    for path in paths:
        view = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if view is None:
            raise _fail(f"cannot read image {path}")
        views.append(view)
    try:
        intrinsics, rms_px = calibrate_from_images(
            views, parse_pattern(pattern), square_mm, min_views=min_views
        )
    except CalibrationError as error:
        raise _fail(f"{images}: {error}") from error
    save_intrinsics(out, intrinsics)
    typer.echo(
        f"wrote {out}: fx={intrinsics.fx:.2f} fy={intrinsics.fy:.2f} cx={intrinsics.cx:.2f} "
        f"cy={intrinsics.cy:.2f} px, rms {rms_px:.3f} px, from {len(views)} images"
    )


@app.command("render-chessboards")
def render_chessboards(
    out: Annotated[Path, typer.Option("--out", file_okay=False, help="Folder for the PNGs.")],
    count: Annotated[int, typer.Option("--count", min=1, help="Number of views.")] = 15,
    seed: Annotated[int, typer.Option("--seed", help="Seed; same seed, same views.")] = 0,
    pattern: PatternOption = "9x6",
    square_mm: SquareOption = 20.0,
    intrinsics_file: Annotated[
        Path | None,
        typer.Option(
            "--intrinsics", exists=True, dir_okay=False, help="Camera to emulate (default VGA)."
        ),
    ] = None,
) -> None:
    """Write emulated chessboard views (and the intrinsics that made them) for `calibrate`."""
    intrinsics: Intrinsics = default_intrinsics()
    if intrinsics_file is not None:
        try:
            intrinsics = load_intrinsics(intrinsics_file)
        except IntrinsicsFileError as error:
            raise _fail(str(error)) from error
    views = render_chessboard_views(intrinsics, count, seed, parse_pattern(pattern), square_mm)
    out.mkdir(parents=True, exist_ok=True)
    for index, view in enumerate(views):
        path = out / f"chessboard_{index:03d}.png"
        if not cv2.imwrite(str(path), view):
            raise _fail(f"cannot write {path}")
    save_intrinsics(out / TRUTH_FILE, intrinsics)
    typer.echo(f"wrote {count} views and {TRUTH_FILE} to {out}")
