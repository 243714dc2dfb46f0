"""The thread policy: applied once per process, the user's OMP_NUM_THREADS honoured, busy cores left alone."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

PROBE = ("import json, os, numba, torch\n"
         "from CatheterRLPlannerLib.threads import apply_thread_policy\n"
         "first = apply_thread_policy()\n"
         "os.environ['OMP_NUM_THREADS'] = '7'\n"
         "second = apply_thread_policy()\n"
         "print(json.dumps({'first': first, 'second': second, 'torch': torch.get_num_threads(),\n"
         "                  'numba': numba.get_num_threads()}))\n")


def _probe(env_overrides: dict) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS")}
    env.update(env_overrides)
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_the_users_omp_num_threads_wins_and_the_policy_is_applied_once():
    result = _probe({"OMP_NUM_THREADS": "1"})
    assert result["first"] == {"threads": 1, "reason": "OMP_NUM_THREADS"}
    assert result["second"] == result["first"], "a second call changes nothing"
    assert result["torch"] == 1 and result["numba"] == 1


@pytest.mark.skipif(len(os.sched_getaffinity(0)) != 2, reason="the two-core case of this machine and CI")
def test_a_busy_core_is_left_to_the_other_process():
    quiet = _probe({})
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        loaded = _probe({})
    finally:
        busy.kill()
        busy.wait()
    assert loaded["first"]["threads"] == 1 and loaded["torch"] == 1 and loaded["numba"] == 1, loaded
    assert quiet["first"]["threads"] >= loaded["first"]["threads"]
