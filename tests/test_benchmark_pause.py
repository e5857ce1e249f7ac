"""benchmarks/common.py's ``paused``: other processes stopped for a timed block, and always
continued after it."""

import importlib.util
import subprocess
import sys
import time
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parents[1] / "benchmarks" / "common.py"


def load_common():
    spec = importlib.util.spec_from_file_location("bench_common", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def state(pid: int) -> str:
    """The process's state letter from /proc (T: stopped)."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def wait_for(pid: int, letters: str) -> str:
    for _ in range(200):
        s = state(pid)
        if s in letters:
            return s
        time.sleep(0.01)
    return state(pid)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_paused_stops_the_processes_in_the_block_and_continues_them_after_a_failure():
    paused = load_common().paused
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        with pytest.raises(RuntimeError), paused([child.pid, 2**22 + 12345]):  # one not there
            assert wait_for(child.pid, "T") == "T"
            raise RuntimeError("the timed block fails")
        assert wait_for(child.pid, "SR") in "SR"  # continued although the block failed
    finally:
        child.kill()
        child.wait()
