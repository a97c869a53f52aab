"""``ldvtool simulate calibration``: a synthetic calibration dataset with its ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli.common import Output
from ldvtool.cli.options import (
    BoardOption,
    SquareOption,
    at_least,
    checked,
    example_rig_option,
    noise_option,
    non_negative,
    output_option,
    positive,
    seed_option,
    size_option,
    workers_option,
)
from ldvtool.cli.output_options import print_options
from ldvtool.cli.parsing import parse_image_size
from ldvtool.cli.progress import progress_callback


@print_options
def calibration(
    output: Annotated[
        Path, output_option("Dataset folder to create (must not exist or be empty).", folder=True)
    ],
    calibration_file: Annotated[
        Path | None, example_rig_option("Calibration file whose beams are rendered")
    ] = None,
    board: BoardOption = "9x6",
    square: SquareOption = 30.0,
    size: Annotated[str, size_option("Image size, px.")] = "1280x1024",
    poses: Annotated[
        int,
        typer.Option(
            "--poses",
            help="Images (board poses) per beam.",
            callback=at_least(2, " (a line needs two points)"),
        ),
    ] = 8,
    # a depth range of 0 puts every spot of a beam at one depth: no line can be fitted
    depth: Annotated[
        float,
        typer.Option(
            "--depth", help="Centre of the spots' depth range (z), mm.", callback=positive("mm")
        ),
    ] = 1500.0,
    depth_range: Annotated[
        float,
        typer.Option(
            "--depth-range",
            help="Depth range covered by each beam's spots, mm.",
            callback=positive("mm"),
        ),
    ] = 500.0,
    intrinsic_views: Annotated[
        int,
        typer.Option(
            "--intrinsic-views",
            help="Chessboard-only views in intrinsics/ (0: none).",
            callback=checked(lambda n: n == 0 or n >= 3, "0 or at least 3"),
        ),
    ] = 12,
    camera_file: Annotated[
        bool,
        typer.Option(
            "--camera-file/--no-camera-file",
            help="Also write DATASET/camera.yaml with the true intrinsics.",
        ),
    ] = False,
    noise: Annotated[
        float, noise_option("Read noise, DN (1 sigma), on 8-bit images.", non_negative("DN"))
    ] = 1.5,
    seed: Annotated[int, seed_option("Seed of everything random.")] = 0,
    workers: Annotated[int | None, workers_option("Processes for rendering.")] = None,
    force: Annotated[
        bool,
        typer.Option(
            "--force", help="Replace a dataset folder (one holding only what this command writes)."
        ),
    ] = False,
    *,
    out: Output,
) -> None:
    """Render a calibration dataset (DATASET/beam_ID/, intrinsics/, truth/) from known beams.

    A camera with lens distortion views a chessboard at random poses; for each beam of the rig,
    --poses images put the board across the beam at depths spread over --depth +- --depth-range/2
    mm, with the laser spot where the beam meets it (Gaussian profile, saturating core, speckle),
    then blur, sensor noise and 8-bit quantisation. truth/rig.yaml holds the true beams and camera,
    truth/images.yaml every board pose and spot. ldvtool calibrate reads the result.
    """
    from ldvtool.calibration.board import parse_board
    from ldvtool.calibration.render import (
        DatasetSpec,
        RenderSettings,
        check_dataset_folder,
        default_camera,
    )
    from ldvtool.cli.common import load_calibration_file
    from ldvtool.errors import OptionError
    from ldvtool.io.examples import example_rig_path

    # before any work: --force replaces a dataset, never another folder or one holding -c
    check_dataset_folder(output, overwrite=force, inputs={"the calibration": calibration_file})
    b = parse_board(board, square)
    wh = parse_image_size(size)
    if depth_range >= 2 * depth:
        raise OptionError(
            f"--depth-range {depth_range} mm reaches behind the camera (--depth {depth} mm)"
        )
    if intrinsic_views == 0 and not camera_file:
        camera_file = True  # a dataset needs intrinsics from somewhere
    rig_path = calibration_file or example_rig_path()
    rig = load_calibration_file(rig_path, min_beams=1).rig
    settings = RenderSettings(read_noise_dn=noise, shot_noise_dn_per_dn=0.05 * (noise / 1.5) ** 2)
    spec = DatasetSpec(
        rig=rig,
        camera=default_camera(wh),
        board=b,
        poses_per_beam=poses,
        depth_mm=depth,
        depth_range_mm=depth_range,
        intrinsic_views=intrinsic_views,
        camera_file=camera_file,
        seed=seed,
        settings=settings,
    )
    summary = _render(out, output, spec, workers, force)
    out.print(
        f"wrote {output}: {summary['images']} images ({intrinsic_views} camera views, "
        f"{poses} per beam for beams {', '.join(map(str, rig.ids))}), truth in {output / 'truth'}"
    )
    out.emit_json({**summary, "rig": str(rig_path), "truth": str(output / "truth" / "rig.yaml")})


def _render(
    out: Output, output: Path, spec: Any, workers: int | None, force: bool
) -> dict[str, Any]:
    from ldvtool.calibration.render import write_dataset

    with progress_callback(out, "rendering", "images") as progress:
        return write_dataset(output, spec, workers=workers, overwrite=force, progress=progress)
