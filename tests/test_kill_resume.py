"""A training run killed outright (``kill -9``: no Ctrl-C handler, no cleanup) resumes from its
last periodic checkpoint to exactly the weights of an uninterrupted run (issue #13).

docs/reliability.md lists this fault with the test behind it.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest
import torch

from torchrl_pcm.cli import main
from torchrl_pcm.world_model import PolicyConditionedWorldModel

MAX_UPDATES = 60
CHECKPOINT_EVERY = 5
TRAIN = ["--max-updates", str(MAX_UPDATES), "--checkpoint-every", str(CHECKPOINT_EVERY), "--batch-episodes", "4",
         "--chunk-len", "20", "--eval-every", "10", "--seed", "3", "--quiet", "--logger", "none"]


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL is POSIX")
def test_kill_9_during_train_then_resume_gives_the_uninterrupted_weights(tmp_path):
    data = tmp_path / "data"
    assert main(["collect", "--env", "Hopper-v5", "--policy", "builtin:hopper_ars_010", "--policy", "random",
                 "--episodes", "2", "--max-steps", "40", "--out", str(data), "--quiet"]) == 0

    killed, run_dir = tmp_path / "killed.pt", tmp_path / "killed"
    command = ["train", "--data", str(data), "--out", str(killed), *TRAIN]
    proc = subprocess.Popen([sys.executable, "-m", "torchrl_pcm.cli", *command],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "last.pt").exists():
            if proc.poll() is not None:
                pytest.fail(f"train ended (status {proc.returncode}) before its first checkpoint: "
                            f"{proc.stderr.read().decode()}")
            if time.monotonic() > deadline:
                pytest.fail("no checkpoint within 120 s")
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    assert not killed.exists()  # nothing but the checkpoint survived
    at_kill = torch.load(run_dir / "last.pt", weights_only=True)["updates"]
    assert 0 < at_kill < MAX_UPDATES and at_kill % CHECKPOINT_EVERY == 0

    # the same command with --resume finishes the run
    assert main([*command, "--resume", str(run_dir / "last.pt")]) == 0
    assert torch.load(run_dir / "last.pt", weights_only=True)["updates"] == MAX_UPDATES

    reference = tmp_path / "reference.pt"
    assert main(["train", "--data", str(data), "--out", str(reference), *TRAIN]) == 0

    resumed = PolicyConditionedWorldModel.load(killed).state_dict()
    uninterrupted = PolicyConditionedWorldModel.load(reference).state_dict()
    assert resumed.keys() == uninterrupted.keys()
    different = [k for k in resumed if not torch.equal(resumed[k], uninterrupted[k])]
    assert not different, f"resumed weights differ from the uninterrupted run's: {different}"
