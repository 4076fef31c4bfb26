"""How long labkit takes to refuse hostile YAML, against reading a real procedure.

Each refusal (an alias bomb, 5000-deep nesting, a file over the size cap, a file of too many
values) should take well under a second and under 100 MB; the peer is parsing the largest shipped
procedure (full_cal.yaml), which every `labkit check full_cal` does. Printed: wall time and
Python peak memory of each case, and its time as a multiple of the peer's. The memory is
measured in a second pass under tracemalloc, so that tracing does not slow the timed pass.

    python benchmarks/yaml_refusal_speed.py          # JSON on the last line
    python benchmarks/yaml_refusal_speed.py --smoke  # one pass of each: it runs, times mean nothing
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

from labkit.core import yamlsrc
from labkit.core.errors import ConfigError
from labkit.procedure.resolve import shipped_dir


def laughs() -> str:
    rows = ['a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, 10):
        rows.append(f"{chr(97 + i)}: &{chr(97 + i)} [" + ", ".join([f"*{chr(96 + i)}"] * 9) + "]")
    return "\n".join(rows) + "\n"


def cases(tmp: Path) -> dict:
    huge = tmp / "huge.yaml"
    huge.write_text("name: huge\nsteps:\n" + "- servo: on\n" * 200_000)
    texts = {"alias bomb": laughs(), "5000-deep nesting": "v: " + "[" * 5000 + "]" * 5000 + "\n",
             "too many values (0.9 MB)": "v: [" + "1, " * 300_000 + "1]\n"}
    out = {name: (lambda t=text: yamlsrc.load_yaml_text(t, "bench.yaml")) for name, text in texts.items()}
    out["200 000 steps (2.4 MB file)"] = lambda: yamlsrc.load_yaml(huge)
    return out


def measure(fn, repeat: int = 3) -> tuple[float, float, str]:
    best = float("inf")
    outcome = "accepted"
    for _ in range(repeat):
        t0 = time.perf_counter()
        try:
            fn()
        except ConfigError as e:
            outcome = f"refused: {e}"
        best = min(best, time.perf_counter() - t0)
    tracemalloc.start()
    try:
        fn()
    except ConfigError:
        pass
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return best, peak, outcome


def main(argv=None) -> None:
    smoke = "--smoke" in (sys.argv[1:] if argv is None else argv)
    repeat = 1 if smoke else 3
    peer_file = shipped_dir() / "full_cal.yaml"
    peer_s, peer_peak, _ = measure(lambda: yamlsrc.load_yaml(peer_file), repeat=1 if smoke else 5)
    print(f"peer: full_cal.yaml ({peer_file.stat().st_size / 1e3:.1f} kB) read in "
          f"{1e3 * peer_s:.1f} ms, peak {peer_peak / 1e6:.2f} MB")
    summary = {"peer_ms": round(1e3 * peer_s, 2), "cases": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name, fn in cases(Path(tmp)).items():
            t, peak, outcome = measure(fn, repeat)
            print(f"{name:<28} {1e3 * t:8.1f} ms ({t / peer_s:6.1f} x peer)  peak "
                  f"{peak / 1e6:6.2f} MB  {outcome[:90]}")
            summary["cases"][name] = {"ms": round(1e3 * t, 2), "ratio_to_peer": round(t / peer_s, 2),
                                      "peak_mb": round(peak / 1e6, 2),
                                      "refused": outcome.startswith("refused")}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
