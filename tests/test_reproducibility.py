"""Same seed ⇒ same episode, bit for bit: the golden episode (russ_sim.golden: one move,
its detection, re-registration and the e_mc check) in another process, with the sensors
in a second process and two compute threads instead of inline on one, and against the
checked-in record.

Regenerate the record on purpose after a change that moves a seeded result:
    python -m russ_sim.golden --write tests/golden/episode.json
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from russ_sim.golden import differences, episode_record

GOLDEN = Path(__file__).parent / "golden" / "episode.json"


def _in_subprocess(tmp_path: Path, sensors: str, threads: int) -> dict:
    out = tmp_path / f"{sensors}_{threads}.json"
    cmd = [sys.executable, "-m", "russ_sim.golden", "--sensors", sensors, "--threads", str(threads), "--json", str(out)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def here() -> dict:
    return episode_record()


@pytest.mark.slow
def test_golden_episode_matches_the_checked_in_record(here):
    s = here["summary"]
    # the episode is the one it claims to be: the move happened, was seen and compensated
    assert s["moves_applied"] == 1 and s["moves_detected"] == 1 and s["resumed"] == [True], s["events"]
    assert s["false_stops"] == 0
    diff = differences(json.loads(GOLDEN.read_text()), here)
    assert not diff, "golden episode changed (regenerate on purpose: python -m russ_sim.golden --write " \
                     f"tests/golden/episode.json):\n" + "\n".join(diff[:30])


@pytest.mark.slow
@pytest.mark.parametrize("sensors, threads", [("inline", 1), ("process", 2)])
def test_same_seed_same_episode_in_another_process(here, tmp_path, sensors, threads):
    other = _in_subprocess(tmp_path, sensors, threads)
    diff = differences(here, other)
    assert not diff, f"{sensors} sensors, {threads} thread(s) in another process:\n" + "\n".join(diff[:30])
