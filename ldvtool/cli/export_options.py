"""The options of ``replay`` and ``measure`` that write or read other tools' formats (ROS 2
bags, UFF 58), one alias each, and what the commands call to use them; the work is
:mod:`ldvtool.io.rosbag` and :mod:`ldvtool.io.uff` (the optional extras ``ros`` and ``uff``)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeVar

import typer

if TYPE_CHECKING:
    from ldvtool.io.recording import ImportOptions
    from ldvtool.io.rosbag_runs import BagTarget

F = TypeVar("F", bound=Callable[..., Any])

BagOption = Annotated[
    Path | None,
    typer.Option(
        "--bag",
        help="Also write a ROS 2 bag folder: beam samples, twists (TwistWithCovarianceStamped, "
        "m/s, rad/s), the integrated pose (PoseStamped and /tf), the calibration; see "
        'docs/formats.md (needs pip install "ldvtool[ros]").',
        file_okay=False,
    ),
]
BagStorage = Literal["mcap", "sqlite3"]
BagStorageOption = Annotated[
    BagStorage, typer.Option("--bag-storage", help="--bag: the storage of the bag.")
]
BagNameOption = Annotated[
    list[str] | None,
    typer.Option(
        "--bag-name",
        help="A topic name or frame id of the bags written or read, KEY=NAME (repeat it); "
        "keys: twist, pose, samples, calibration, tf, tf_static, camera_frame, origin_frame, "
        "body_frame. samples also names the topic a bag recording is read from.",
        metavar="KEY=NAME",
        show_default=False,
    ),
]
BeamsUffOption = Annotated[
    Path | None,
    typer.Option(
        "--beams-uff",
        help="Write the beam velocities as UFF 58 records, one per beam (needs pip install "
        '"ldvtool[uff]").',
        dir_okay=False,
    ),
]
UffBeamsOption = Annotated[
    str | None,
    typer.Option(
        "--uff-beams",
        help="A UFF recording: the beam id of each UFF 58 record in file order, "
        "comma-separated (default: each record's response node).",
        metavar="ID,ID,...",
    ),
]


@dataclass(frozen=True)
class ExportRequest:
    """The export options as given (checked by :func:`exports` once ``--force`` is known)."""

    bag: Path | None = None
    storage: str = "mcap"
    names: tuple[str, ...] = ()
    beams_uff: Path | None = None
    uff_beams: str | None = None


_BAG_PARAMETERS: tuple[tuple[str, Any, Any], ...] = (
    ("bag", BagOption, None),
    ("bag_storage", BagStorageOption, "mcap"),
    ("bag_name", BagNameOption, None),
)
_UFF_PARAMETERS: tuple[tuple[str, Any, Any], ...] = (
    ("beams_uff", BeamsUffOption, None),
    ("uff_beams", UffBeamsOption, None),
)


def export_options(*, uff: bool) -> Callable[[F], F]:
    """Give a command ``--bag``, ``--bag-storage``, ``--bag-name`` and, with ``uff``,
    ``--beams-uff`` and ``--uff-beams``, as one parameter ``export`` (an
    :class:`ExportRequest`; see :func:`ldvtool.cli.options.option_group`)."""
    from ldvtool.cli.option_group import option_group

    def build(
        bag: Path | None,
        bag_storage: str,
        bag_name: list[str] | None,
        beams_uff: Path | None = None,
        uff_beams: str | None = None,
    ) -> ExportRequest:
        return ExportRequest(bag, bag_storage, tuple(bag_name or ()), beams_uff, uff_beams)

    parameters = _BAG_PARAMETERS + (_UFF_PARAMETERS if uff else ())
    return option_group("export", parameters, build)


@dataclass(frozen=True)
class Exports:
    """The checked export options of one command."""

    bag: BagTarget | None = None
    beams_uff: Path | None = None

    @property
    def asked(self) -> bool:
        """Whether something is to be written."""
        return self.bag is not None or self.beams_uff is not None

    def written(self) -> dict[str, str]:
        """What the exports wrote, for the report and ``--json``: ``bag`` (the folder) and
        ``beams_uff`` (the file), those asked for."""
        paths = {"bag": None if self.bag is None else self.bag.path, "beams_uff": self.beams_uff}
        return {key: str(path) for key, path in paths.items() if path is not None}


def exports(
    request: ExportRequest, *, force: bool, inputs: Mapping[str, Any] | None = None
) -> Exports:
    """The options checked before any work: the extras installed, the outputs free (or
    ``force``), the names well formed."""
    from ldvtool.errors import OptionError
    from ldvtool.io.atomic import check_outputs

    bag, storage, names, beams_uff = (
        request.bag,
        request.storage,
        list(request.names),
        request.beams_uff,
    )

    kind = _recording_kind(inputs)
    if bag is None and storage != "mcap":
        raise OptionError("--bag-storage needs --bag")
    unread = [n for n in names if kind != "bag" or n.partition("=")[0].strip() != "samples"]
    if bag is None and unread:
        raise OptionError(
            f"--bag-name {unread[0]!r} needs --bag"
            + (" (a bag read as the recording takes samples=TOPIC only)" if kind == "bag" else "")
        )
    if request.uff_beams is not None and kind != "uff":
        raise OptionError("--uff-beams needs a UFF recording (.uff) to read")
    target = None
    if bag is not None:
        from ldvtool.io.rosbag import BagNames, check_bag_output, require_rosbags
        from ldvtool.io.rosbag_runs import BagTarget

        require_rosbags()
        for what, path in (inputs or {}).items():
            if path is not None and Path(path).resolve().is_relative_to(bag.resolve()):
                raise OptionError(f"--bag {bag} holds {what} {path}: give another folder")
        check_bag_output(bag, force=force)
        target = BagTarget(bag, storage, BagNames.parse(names or []), force)
    if beams_uff is not None:
        from ldvtool.io.uff import require_pyuff

        require_pyuff()
        check_outputs({"--beams-uff": beams_uff}, force=force, inputs=inputs)
    return Exports(target, beams_uff)


def _recording_kind(inputs: Mapping[str, Any] | None) -> str | None:
    """The kind of the command's recording (``bag``: ``--bag-name samples=...`` reads it;
    ``uff``: ``--uff-beams`` does), None without one."""
    from ldvtool.errors import LdvError
    from ldvtool.io.recording import recording_kind

    path = (inputs or {}).get("the recording")
    try:
        return None if path is None else recording_kind(path)
    except LdvError:  # not a recording type at all: the reader says so
        return None


def import_options(request: ExportRequest) -> ImportOptions:
    """How ``replay`` reads a bag or UFF recording: the sample topic (``--bag-name
    samples=...``) and ``--uff-beams``."""
    from ldvtool.errors import OptionError
    from ldvtool.io.recording import ImportOptions

    names, uff_beams = request.names, request.uff_beams

    topic = None
    if names:
        from ldvtool.io.rosbag import BagNames

        topic = BagNames.parse(list(names)).samples
    beams = None
    if uff_beams is not None:
        try:
            beams = tuple(int(x) for x in uff_beams.split(","))
        except ValueError:
            raise OptionError(
                f"--uff-beams must be integer beam ids separated by commas, got {uff_beams!r}"
            ) from None
    return ImportOptions(bag_topic=topic, uff_beams=beams)


def replay_exports(
    ex: Exports, reader: Any, open_output: Any, write_pose: Any, cal: Any
) -> tuple[Any, Any, Any]:
    """``replay``'s recording, ``open_output`` and ``write_pose`` with the bag and the beams'
    UFF file written too (all of them only when the replay succeeds), the warnings printed."""
    from ldvtool.cli.common import print_warnings
    from ldvtool.io.rosbag_runs import replay_with_bag

    text = _calibration_text(cal) if ex.bag is not None else None
    reader, open_output, write_pose, warnings = replay_with_bag(
        ex.bag, reader, open_output, write_pose, cal.rig, text
    )
    print_warnings(warnings)
    if ex.beams_uff is not None:
        from ldvtool.io.uff import UffBeamsWriter

        # outermost: the UFF file is written before the bag and the table are put in place
        beams = UffBeamsWriter(ex.beams_uff, reader, cal.rig.ids)
        reader, open_output = beams, beams.opener(open_output)
    return reader, open_output, write_pose


def live_bags(ex: Exports, cal: Any, beam_noise_mm_s: Any, metadata: Any) -> list[Any]:
    """``measure``'s sinks: the bag of the run (:class:`ldvtool.io.rosbag.LiveBag`), or none."""
    if ex.bag is None:
        return []
    from ldvtool.io.rosbag_runs import LiveBag

    return [LiveBag(ex.bag, cal.rig, _calibration_text(cal), beam_noise_mm_s, metadata)]


def _calibration_text(cal: Any) -> str | None:
    """The calibration file's text (None for a calibration without a file)."""
    from ldvtool.io.files import read_input_bytes

    if not cal.path:
        return None
    return read_input_bytes(cal.path, "a calibration file").decode("utf-8", "replace")
