"""`tracker replay RECORDING`: the poses of a recording, one JSON object per line (or CSV rows, or
an OpenSim .sto of the orientations for OpenSense).

The recording's own pipeline options (a daemon recording stores them) give the live run's poses
bit for bit; ``--method`` re-runs the same bytes through another fusion method.
"""

from __future__ import annotations

import io
import itertools
import sys
from pathlib import Path

from drivers.recording import RecordingReader
from drivers.samples import BusSample
from tracker.commands import output_file_problem
from tracker.payloads import encode_pose_json
from tracker.pipeline import METHODS
from tracker.pose_csv import PoseCsvWriter
from tracker.pose_sto import PoseStoWriter
from tracker.replay import (
    DECODER_STATE_CHANNEL,
    INPUT_CHANNELS,
    XM_CHANNEL,
    pipeline_for_recording,
    pipeline_inputs,
    run_records,
)
from tracker.smoothing import smoothed_poses

NAME = "replay"
HELP = ("replay a recording (tracker simulate or the daemon's) into poses, one JSON line each (or CSV, or "
        "an OpenSim .sto of the orientations)")
FORMATS = ("jsonl", "csv", "sto")
SUFFIX_FORMATS = {".csv": "csv", ".sto": "sto"}


def add_arguments(p) -> None:
    p.add_argument("recording", type=Path, nargs="+",
                   help="an MCAP recording; a rotated one's parts in order (run.mcap run.part2.mcap ...)")
    p.add_argument("--out", type=Path, default=None, help="write the poses here (default: stdout)")
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="jsonl (the zenoh payloads, one per line), csv (tracker.pose_csv: a header, one "
                        "row per pose, the covariance as six standard deviations) or sto (tracker.pose_sto: "
                        "OpenSim's quaternion table for OpenSense, a row per sample, a column per MTx); "
                        "default: by --out's suffix (.csv, .sto), else jsonl")
    p.add_argument("--method", choices=sorted(METHODS), default=None,
                   help="fusion method, as tracker eval defines it, on the recording's configuration "
                        "(default: the one the recording was made with, else the default)")
    p.add_argument("--smooth", action="store_true",
                   help="RTS-smoothed poses (offline: each pose sees about 6 s of the future)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def output_format(out: Path | None, asked: str | None) -> str:
    """The --format asked for, else what --out's suffix says (.csv, .sto), else jsonl."""
    if asked is not None:
        return asked
    return SUFFIX_FORMATS.get(out.suffix.lower(), "jsonl") if out is not None else "jsonl"


def _parts(paths: list[Path]) -> list[RecordingReader]:
    """The readers of a recording's parts, checked to follow each other (drivers/RECORDING_FORMAT.md:
    a later part continues the byte streams of the one named in its ``previous``). ValueError names
    the file and what is wrong."""
    readers = []
    for path in paths:
        if path.is_dir():
            raise ValueError(f"{path}: a directory, not a recording")
        if not path.is_file():
            raise ValueError(f"{path}: no such file")
        reader = RecordingReader(path)
        if reader.truncated and not reader.channels:
            raise ValueError(f"{path}: not a recording that can be read ({reader.error})")
        previous = reader.metadata.get("previous")
        if not readers and previous is not None and not _starts_with_decoder_state(reader):
            raise ValueError(
                f"{path}: part {reader.metadata.get('part', '?')} of a rotated recording, which continues "
                f"the byte streams of {previous}: replay the parts in order from the first "
                f"(tracker replay FIRST.mcap ... {path.name})")
        if readers and previous != readers[-1].path.name:
            raise ValueError(f"{path}: does not continue {readers[-1].path.name} (its previous part is "
                             f"{previous!r}); give the parts in order")
        readers.append(reader)
    return readers


def _starts_with_decoder_state(reader: RecordingReader) -> bool:
    """A later part that the daemon began with its decoders' state (since 2026-12-24): it replays
    alone, from the sample where it starts (its filter started afresh there)."""
    first = next(iter(reader.messages()), None)
    return first is not None and first[0] == DECODER_STATE_CHANNEL


def sto_columns(readers: list[RecordingReader], segment_names: dict[int, str]) -> tuple[list[str], list[str]]:
    """(columns, absent): the configured segments whose MTx is on the recording's bus (the DIDs of its
    first sample), and those that are not. An absent segment never has a pose, so as a column it
    would keep every row out of the .sto (OpenSense takes no empty cell). A recording without a
    sample keeps every configured segment."""
    # the decoder state too: a later part replayed alone decodes its MTData with the layout it holds
    records = itertools.chain.from_iterable(r.messages(DECODER_STATE_CHANNEL, XM_CHANNEL) for r in readers)
    items = pipeline_inputs(records)
    first = next((item for item in items if isinstance(item, BusSample)), None)
    if first is None:
        return list(segment_names.values()), []
    present = [name for did, name in segment_names.items() if did in first.dids]
    return present, [name for did, name in segment_names.items() if did not in first.dids]


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and a.samefile(b)
    except OSError:
        return False


def main(args) -> int:
    try:
        readers = _parts(list(args.recording))
        if args.out is not None:
            if any(_same_file(args.out, r.path) for r in readers):
                raise ValueError(f"--out {args.out}: that is the recording being replayed")
            problem = output_file_problem(args.out)
            if problem is not None:
                raise ValueError(f"--out: {problem}")
        pipeline = pipeline_for_recording(readers[0], method=args.method)
    except (ValueError, OSError) as e:
        print(f"tracker replay: {e}", file=sys.stderr)
        return 2
    fmt = output_format(args.out, args.format)
    show = not args.quiet and sys.stderr.isatty()
    # a progress bar needs the length: one more pass over the XM channel, only when one is shown
    total = sum(1 for r in readers for _ in r.messages(XM_CHANNEL)) if show else 0
    try:
        out = open(args.out, "wb") if args.out else sys.stdout.buffer  # noqa: SIM115 - closed below
    except OSError as e:
        print(f"tracker replay: --out {args.out}: cannot write: {e.strerror or e}", file=sys.stderr)
        return 2
    text = io.TextIOWrapper(out, encoding="utf-8", newline="", write_through=True) if fmt != "jsonl" else None
    table = None
    if fmt == "csv":
        table = PoseCsvWriter(text)
    elif fmt == "sto":
        columns, absent = sto_columns(readers, pipeline.segment_names)
        if absent:
            print(f"tracker replay: no .sto column for {', '.join(absent)}: configured, but its MTx is not "
                  f"on the recording's bus", file=sys.stderr)
        try:
            table = PoseStoWriter(text, columns, pipeline.options.rate_hz)
        except ValueError as e:
            text.detach()
            if args.out:
                out.close()
            print(f"tracker replay: --format sto: {e}", file=sys.stderr)
            return 2
    n = 0
    try:
        records = itertools.chain.from_iterable(r.messages(*INPUT_CHANNELS) for r in readers)
        if args.smooth:
            poses = smoothed_poses(pipeline_inputs(records), pipeline)
        else:
            poses = run_records(records, pipeline)
        for pose in poses:
            if table is not None:
                table.write(pose)
            else:
                out.write(encode_pose_json(pose) + b"\n")
            n += 1
            if show and n % 600 == 0:
                done = min(1.0, pipeline.samples / max(total, 1))
                bar = "#" * int(30 * done)
                print(f"\r[{bar:<30s}] {100 * done:5.1f} %  {n} poses", end="", file=sys.stderr, flush=True)
        if isinstance(table, PoseStoWriter):
            table.close()
    finally:
        if text is not None:
            text.detach()  # the stream stays ours to close (stdout: to keep)
        if args.out:
            out.close()
        else:
            out.flush()
    if show:
        print(file=sys.stderr)
    for reader in readers:  # a crash or a copy cut short: what came before is all replayed (even --quiet)
        if reader.truncated:
            print(f"tracker replay: {reader.path} ends early after {len(reader)} messages ({reader.error}); "
                  f"the poses go up to there", file=sys.stderr)
    if isinstance(table, PoseStoWriter) and table.rows_skipped:
        print(f"tracker replay: {table.rows_skipped} sample(s) left out of the .sto (a segment without a "
              f"pose there: not started yet, or its MTx lost); {table.rows} rows written", file=sys.stderr)
    if not args.quiet:
        stats = {name: vars(s) | {"last_fix": None} for name, s in pipeline.segment_stats().items()}
        print(f"tracker replay: {n} poses from {pipeline.samples} samples; {stats}", file=sys.stderr)
    return 0

