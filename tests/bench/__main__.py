"""Run every benchmark module, print one table and write JSON.

A row is a dict with ``group``, ``name``, ``value``, ``unit`` and optionally ``target``
(text such as "<= 10"), ``ok`` (bool) and ``detail``. Timings are medians of repeated runs;
ratios are measured side by side in the same run.
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import platform
import sys
import time
from pathlib import Path

import tests.bench as bench_pkg


def main() -> int:
    parser = argparse.ArgumentParser(prog="make bench")
    parser.add_argument("--json", default="out/bench.json", help="where to write the results")
    parser.add_argument("--only", default="", help="run only modules whose name contains this")
    args = parser.parse_args()
    rows, failed = [], []
    names = sorted(m.name for m in pkgutil.iter_modules(bench_pkg.__path__)
                   if m.name.startswith("bench_") and args.only in m.name)
    for name in names:
        t0 = time.perf_counter()
        print(f"running {name} ...", file=sys.stderr, flush=True)
        try:
            module_rows = importlib.import_module(f"tests.bench.{name}").run()
        except Exception as exc:  # a broken benchmark is reported, the others still run
            failed.append(name)
            module_rows = [{"group": name, "name": "ERROR", "value": None, "unit": "",
                            "detail": f"{type(exc).__name__}: {exc}", "ok": False}]
        for r in module_rows:
            r.setdefault("group", name.removeprefix("bench_"))
        rows.extend(module_rows)
        print(f"  {name}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    _print_table(rows)
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": platform.platform(), "python": platform.python_version(),
                               "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "rows": rows},
                              indent=2))
    print(f"\nwrote {out}")
    return 1 if failed else 0


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def _print_table(rows: list[dict]) -> None:
    cols = ["group", "name", "value", "unit", "target", "ok", "detail"]
    cells = [[_fmt(r.get(c)) if c != "ok" else ("" if "ok" not in r else
              ("yes" if r["ok"] else "NO")) for c in cols] for r in rows]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(cols)]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)))
    print("  ".join("-" * w for w in widths))
    for row in cells:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)))


if __name__ == "__main__":
    sys.exit(main())
