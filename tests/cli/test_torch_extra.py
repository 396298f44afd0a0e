"""Without torch (a `pip install swarmctl` with no extras), a command that needs it says so in one plain message
naming the extra, exit 2, and writes nothing; commands that need no torch run. torch is hidden from the child
process (``sys.modules['torch'] = None`` makes ``import torch`` fail as on a machine without it)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def run_without_torch(tmp_path: Path, *argv: str) -> subprocess.CompletedProcess:
    code = ("import sys\nsys.modules['torch'] = None\nfrom swarmctl.cli.app import main\n"
            f"sys.argv = ['swarmctl', *{list(argv)!r}]\nmain()\n")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path)


def test_train_without_torch_names_the_extra(tmp_path):
    out = tmp_path / "run"
    proc = run_without_torch(tmp_path, "train", str(REPO / "missions" / "triangle.yaml"), "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    assert 'pip install "swarmctl[train]"' in proc.stderr and "needs torch" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()


def test_a_greedy_simulation_needs_no_torch(tmp_path):
    proc = run_without_torch(tmp_path, "sim", str(REPO / "missions" / "triangle.yaml"), "--policy", "greedy")
    assert proc.returncode in (0, 1), proc.stderr  # 1: the formation not reached in that episode
    assert "torch" not in proc.stderr
