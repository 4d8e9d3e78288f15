"""The message tables of docs/can.md, generated from io/can/tiwm.dbc so that they cannot drift.

python -m tiwm.io.can.doc docs/can.md          rewrite the generated block in place
python -m tiwm.io.can.doc --check docs/can.md  exit 1 if the block differs (a test runs this)
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from tiwm.io.can.load import bus_load
from tiwm.io.can.protocol import MESSAGE_SETS, load_database

BEGIN = "<!-- generated from io/can/tiwm.dbc by `python -m tiwm.io.can.doc docs/can.md`: begin -->"
END = "<!-- generated: end -->"


def _signal(sig) -> str:
    text = f"{sig.name} {sig.start}\\|{sig.length}{'s' if sig.is_signed else ''}"
    if sig.scale != 1 or sig.offset != 0:
        text += f" ×{sig.scale:g}" + (f" +{sig.offset:g}" if sig.offset else "")
    return text + (f" {sig.unit}" if sig.unit else "")


def _signals(msg) -> str:
    """The message's signals; a numbered series (X00, X01, ...) evenly spaced is written once."""
    sigs = [s for s in msg.signals if s.name not in ("CRC", "COUNTER")]
    series: dict[str, list] = {}
    for sig in sigs:
        m = re.fullmatch(r"([A-Z]+)(\d\d)", sig.name)
        if m:
            series.setdefault(m.group(1), []).append(sig)
    out, done = [], set()
    for sig in sigs:
        m = re.fullmatch(r"([A-Z]+)(\d\d)", sig.name)
        prefix = m.group(1) if m else ""
        run = series.get(prefix, []) if m else []
        step = {b.start - a.start for a, b in zip(run, run[1:])}
        if len(run) > 2 and len(step) == 1:
            if prefix not in done:
                done.add(prefix)
                first, last = run[0], run[-1]
                text = _signal(first).replace(
                    f"{first.name} {first.start}", f"{first.name}..{last.name} {first.start}+{step.pop()}i", 1
                )
                out.append(text)
            continue
        out.append(_signal(sig))
    return ", ".join(out)


def render(db=None) -> str:
    db = db or load_database()
    sets = {
        name: fd
        for fd, roles in MESSAGE_SETS.items()
        for v in roles.values()
        for name in (v if isinstance(v, tuple) else (v,))
        if name
    }
    lines = [
        "| ID | message | DLC | set | cycle (ms) | E2E data ID | signals (start\\|length, s = signed, × scale) |",
        "|---|---|---|---|---|---|---|",
    ]
    for msg in sorted(db.messages, key=lambda m: m.frame_id):
        cycle = msg.cycle_time if msg.cycle_time else "per plan"
        data_id = int(msg.dbc.attributes["E2EDataID"].value)
        sigs = _signals(msg)
        lines.append(
            f"| 0x{msg.frame_id:03X} | {msg.name} | {msg.length} | {'FD' if sets.get(msg.name) else 'classic'} "
            f"| {cycle} | 0x{data_id:04X} | {sigs} |"
        )
    tables: dict[str, str] = {}
    for msg in db.messages:
        for sig in msg.signals:
            if sig.choices:
                tables[sig.name] = ", ".join(f"{int(k)} {v}" for k, v in sorted(sig.choices.items()))
    lines += ["", "Value tables: " + "; ".join(f"{name} {values}" for name, values in sorted(tables.items())) + "."]
    lines += [
        "",
        "| set | bit rate | frames per plan | wire time per plan | load at 2 Hz replanning | at 10 Hz |",
        "|---|---|---|---|---|---|",
    ]
    for fd in (False, True):
        two, ten = bus_load(fd, 2.0, db=db), bus_load(fd, 10.0, db=db)
        rate = "500 kbit/s arbitration, 2 Mbit/s data" if fd else "500 kbit/s"
        lines.append(
            f"| {'CAN FD' if fd else 'classic'} | {rate} | {two['frames_per_plan']} | {two['plan_ms']:.1f} ms "
            f"| {100 * two['load']:.1f} % | {100 * ten['load']:.1f} % |"
        )
    return "\n".join([BEGIN, *lines, END])


def rewrite(text: str) -> str:
    head, _, rest = text.partition(BEGIN)
    _, found, tail = rest.partition(END)
    if not found:
        raise ValueError(f"no generated block ({BEGIN} ... {END}) in the document")
    return head + render() + tail


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tiwm.io.can.doc", description=__doc__.splitlines()[0])
    p.add_argument("doc", type=Path)
    p.add_argument("--check", action="store_true", help="only check that the generated block is current")
    args = p.parse_args(argv)
    text = args.doc.read_text()
    new = rewrite(text)
    if args.check:
        if new != text:
            print(
                f"{args.doc}: the message tables differ from io/can/tiwm.dbc; run python -m tiwm.io.can.doc {args.doc}",
                file=sys.stderr,
            )
            return 1
        return 0
    args.doc.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
