"""One robot's pipeline run (tools/robots_cpu.sh) summarised as one JSON record.

python tools/robots_summary.py NAME ROBOT_FILE RUN_DIR OUT_JSON
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path


def _read(p: Path):
    return json.loads(p.read_text()) if p.is_file() else None


def main(name: str, robot_file: str, run_dir: str, out_json: str) -> None:
    w = Path(run_dir)
    meta = _read(w / "data" / "meta.json") or {}
    rec: dict = {"robot": name, "file": robot_file, "robot_record": meta.get("robot")}
    log = (w / "log.txt").read_text() if (w / "log.txt").is_file() else ""
    # "<seconds>s rc=<code>: <command>" lines, one a stage
    rec["stages"] = [
        {"seconds": int(s), "rc": int(rc), "command": cmd}
        for s, rc, cmd in re.findall(r"^(\d+)s rc=(\d+): (.*)$", log, re.M)
    ]
    rec["heldout"] = _read(w / "run" / "heldout_metrics.json")
    ev = _read(w / "eval" / "results.json")
    rec["evaluate"] = (
        None if ev is None else {"summary": ev.get("summary"), "command": ev.get("command")}
    )
    pl = _read(w / "plan" / "results.json")
    rec["plan"] = None if pl is None else {"summary": pl.get("summary"), "task": pl.get("task")}
    dm = _read(w / "damage" / "results.json")
    rec["damage"] = None
    if dm is not None:
        keys = ("scenario", "truth", "detected", "identified", "joint", "angle_deg", "total_time_s")
        rec["damage"] = {k: dm.get(k) for k in keys}
        rec["damage"]["recovery"] = {
            k: v for k, v in (dm.get("recovery") or {}).items() if not isinstance(v, (list, dict))
        }
    Path(out_json).parent.mkdir(parents=True, exist_ok=True)
    Path(out_json).write_text(json.dumps(rec, indent=1))
    print(f"{name}: wrote {out_json}")


if __name__ == "__main__":
    main(*sys.argv[1:5])
