"""`gaitopt inspect`, `gaitopt export`, `gaitopt report`."""
from __future__ import annotations

import argparse
import json
import os
import sys

RECOVER_HINT = "recover with `mcap recover {f} -o FIXED.mcap` or `gaitopt inspect --recover {f} OUT.mcap`"


def _inspect(args: argparse.Namespace) -> int:
    from protocol import mcap

    try:
        scan = mcap.scan_mcap(args.file)
    except (OSError, ValueError) as exc:
        print(f"gaitopt inspect: {exc}", file=sys.stderr)
        return 2
    info = mcap.summarize(scan)
    info["file"] = args.file
    if args.recover:
        if not args.out:
            print("gaitopt inspect: --recover needs an output path: "
                  "gaitopt inspect --recover FILE OUT.mcap", file=sys.stderr)
            return 2
        if os.path.abspath(args.out) == os.path.abspath(args.file):
            print("gaitopt inspect: refusing to overwrite the input; give another OUT",
                  file=sys.stderr)
            return 2
        n = mcap.rewrite(scan, args.out)
        info["recovered"] = {"out": args.out, "messages": n}
    elif args.out:
        print("gaitopt inspect: a second path is only used with --recover", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(info, indent=1, sort_keys=True))
    else:
        _print_info(info)
    if args.recover:
        if info["messages"] == 0:
            print(f"nothing readable in {args.file}; {args.out} holds no messages",
                  file=sys.stderr)
            return 1
        print(f"recovered {info['recovered']['messages']} messages into {args.out}")
        return 0
    if not scan.complete:
        end = "n/a" if info["end_s"] is None else f"{info['end_s']:.6f} s"
        print(f"{args.file}: {scan.error}; {info['messages']} messages readable "
              f"up to t={end}; " + RECOVER_HINT.format(f=args.file), file=sys.stderr)
        return 1
    return 0


def _print_info(info: dict) -> None:
    state = "complete" if info["complete"] else f"TRUNCATED ({info['error']})"
    print(f"{info['file']}: {state}, {info['messages']} messages, library {info['library']!r}")
    if info["start_s"] is not None:
        print(f"time range: {info['start_s']:.6f} .. {info['end_s']:.6f} s")
    w = max([len(c["topic"]) for c in info["channels"]] + [5])
    print("channels:")
    for c in info["channels"]:
        print(f"  {c['topic']:<{w}}  {c['schema']:<26} {c['messages']:>8}")
    for name, md in info["metadata"].items():
        print(f"metadata {name}:")
        for k in sorted(md):
            v = md[k] if len(md[k]) <= 200 else md[k][:200] + "..."
            print(f"  {k} = {v}")
    for a in info["attachments"]:
        print(f"attachment {a['name']} ({a['media_type']}, {a['bytes']} bytes)")


def _load(src: str, cmd: str):
    from .opensim_export import coverage_warning, load_trajectory

    try:
        traj = load_trajectory(src)
        warn = coverage_warning(traj)
        if warn:
            print(f"gaitopt {cmd}: {warn}", file=sys.stderr)
        return traj
    except (OSError, ValueError, KeyError) as exc:
        hint = ""
        if "truncated" in str(exc):
            hint = "; " + RECOVER_HINT.format(f=src)
        print(f"gaitopt {cmd}: {exc}{hint}", file=sys.stderr)
        return None


def _terminal(traj, cmd: str):
    """The terminal-constraint check of a recording, told on stderr when not met."""
    from .terminal_check import from_trajectory

    try:
        chk = from_trajectory(traj)
    except (ValueError, KeyError, IndexError) as exc:
        print(f"gaitopt {cmd}: cannot check the terminal constraints: {exc}", file=sys.stderr)
        return None
    if not chk.met:
        print(f"gaitopt {cmd}: {chk.summary()}", file=sys.stderr)
    return chk


def _export(args: argparse.Namespace) -> int:
    from .opensim_export import export_opensim
    from .terminal_check import write_check

    traj = _load(args.source, "export")
    if traj is None:
        return 2
    chk = _terminal(traj, "export")
    if chk is not None and not chk.met and not args.half_cycle:
        print("gaitopt export: the full cycle below is the half cycle plus its mirror, so it "
              "jumps at the mid point; `gaitopt export --half-cycle` writes the simulated half "
              "cycle alone", file=sys.stderr)
    paths = export_opensim(traj, args.outdir, mirror_to_full_cycle=not args.half_cycle)
    if chk is not None:
        paths.append(write_check(chk, args.outdir))
    for p in paths:
        print(p)
    return 0


def _report(args: argparse.Namespace) -> int:
    from .report import make_report

    traj = _load(args.source, "report")
    if traj is None:
        return 2
    out = args.out
    if out is None:
        out = (os.path.join(args.source, "report") if os.path.isdir(args.source)
               else os.path.splitext(args.source)[0] + "_report")
    if args.compare and not os.path.isfile(args.compare):
        print(f"gaitopt report: no comparison file {args.compare}", file=sys.stderr)
        return 2
    try:
        res = make_report(traj, out, compare_csv=args.compare)
    except ValueError as exc:
        print(f"gaitopt report: {exc}", file=sys.stderr)
        return 2
    print(res["table_text"])
    chk = res.get("terminal")
    if chk is not None:
        print(chk.summary())
        if not chk.met:
            print(f"gaitopt report: {chk.summary(top=3)}", file=sys.stderr)
    from protocol.files import atomic_write

    from .walkcheck import walk_check
    wc = walk_check(traj)
    print(wc.summary())
    wc_path = os.path.join(out, "walk_check.json")
    atomic_write(wc_path, (json.dumps(wc.to_json(), indent=1) + "\n").encode())
    res["files"].append(wc_path)
    print(f"heel strike: {res['cycle'].method}; events (% cycle): "
          + ", ".join(f"{k} {v:.1f}" for k, v in res["cycle"].events.items()))
    for p in res["files"]:
        print(p)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the output commands to the `gaitopt` parser."""
    p = sub.add_parser("inspect", help="channels, time range and metadata of an MCAP file; "
                       "detects and recovers truncated files")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("out", nargs="?", metavar="OUT.mcap", help="output of --recover")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--recover", action="store_true",
                   help="rewrite every readable message of FILE into a valid OUT.mcap")
    p.set_defaults(func=_inspect)

    p = sub.add_parser("export", help="full gait cycle as OpenSim files (coordinates.mot, "
                       "grf.mot, excitations.sto, activations.sto)")
    p.add_argument("source", metavar="RUN_DIR_OR_MCAP",
                   help="a trajectory MCAP, or a run directory holding best.mcap")
    p.add_argument("--format", choices=("opensim",), default="opensim")
    p.add_argument("--half-cycle", action="store_true",
                   help="write the simulated half cycle alone (no mirrored second half)")
    p.add_argument("outdir", metavar="OUTDIR")
    p.set_defaults(func=_export)

    p = sub.add_parser("report", help="paper-style figures (Figs. 4-9) and Table 1")
    p.add_argument("source", metavar="RUN_DIR_OR_MCAP")
    p.add_argument("--out", metavar="DIR", help="output folder (default RUN_DIR/report or "
                   "<file>_report)")
    p.add_argument("--compare", metavar="FILE.csv", help="comparison data: a 'percent' column "
                   "plus coordinate (deg), ground_force_v* (N, right foot) or muscle columns, "
                   "optional <name>_sd columns; drawn as grey bands")
    p.set_defaults(func=_report)
