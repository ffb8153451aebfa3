"""Summarise an ncu source page of a chamfer kernel: where its instructions go.

Input: ``ncu -i REPORT --page source --csv --print-source sass > FILE`` of a
report collected with ``--section SourceCounters`` (``deploy/gpu/session.sh``,
step ``source``).  Prints the executed warp instructions and the mean active
lanes of one warp instruction, the instruction classes by share, and, given
the launch's comparisons (``--comparisons``), the warp instructions a
comparison costs.
"""
from __future__ import annotations

import argparse
import csv
import sys
from collections import Counter

CLASSES = {
    "integer and address": {"IMAD", "IADD3", "LOP3", "SHF", "LEA", "ISETP", "SEL", "IABS", "VIADD", "I2FP", "F2I",
                            "IMNMX", "VIMNMX", "LEA.HI", "PRMT", "FLO", "POPC", "BREV", "IMUL"},
    "float arithmetic": {"FFMA", "FADD", "FMUL", "FSETP", "FMNMX", "FSEL", "MUFU", "FCHK", "DADD", "DFMA", "DMUL",
                         "F2F", "FRND", "DSETP"},
    "global memory": {"LDG", "STG", "RED", "ATOM", "LD", "ST"},
    "local memory (spills)": {"LDL", "STL"},
    "shared memory": {"LDS", "STS", "ATOMS", "LDSM"},
    "branch and convergence": {"BRA", "BSSY", "BSYNC", "BAR", "WARPSYNC", "EXIT", "CALL", "RET", "BMOV", "YIELD",
                               "JMP", "BRX"},
    "warp-wide": {"SHFL", "VOTE", "MATCH", "REDUX"},
    "constants and moves": {"LDC", "ULDC", "MOV", "UMOV", "CS2R", "S2R", "S2UR", "R2UR", "PLOP3", "P2R", "R2P",
                            "UIADD3", "USHF", "ULEA", "ULOP3", "UISETP", "USEL", "UIMAD", "UPLOP3", "NOP"},
}


def opcode(text: str) -> str:
    words = text.split()
    if words and words[0].startswith("@"):
        words = words[1:]
    return words[0].split(".")[0] if words else ""


def summarise(path: str) -> tuple[float, float, Counter]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header = next((i for i, r in enumerate(rows) if "Instructions Executed" in r), None)
    if header is None:
        raise SystemExit(f"{path}: no 'Instructions Executed' column (an ncu --page source --csv of SourceCounters?)")
    col = {name: i for i, name in enumerate(rows[header])}
    warp = lanes = 0.0
    by_class: Counter = Counter()
    for r in rows[header + 1:]:
        if len(r) <= col["Instructions Executed"] or not r[col["Instructions Executed"]].strip():
            continue
        try:
            n = float(r[col["Instructions Executed"]])
            t = float(r[col["Thread Instructions Executed"]])
        except ValueError:
            continue
        op = opcode(r[col["Source"]])
        warp += n
        lanes += t
        by_class[next((k for k, ops in CLASSES.items() if op in ops), "other")] += n
    return warp, lanes, by_class


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("csv", help="ncu --page source --csv --print-source sass output")
    ap.add_argument("--comparisons", type=int, help="(candidate, camera) pairs of the profiled launch")
    args = ap.parse_args(argv)
    warp, lanes, by_class = summarise(args.csv)
    print(f"warp instructions executed {warp:,.0f}; mean active lanes {lanes / max(warp, 1):.1f} of 32")
    if args.comparisons:
        print(f"warp instructions a comparison {warp / args.comparisons:,.0f}")
    for name, n in by_class.most_common():
        print(f"  {name:26s} {100 * n / warp:5.1f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
