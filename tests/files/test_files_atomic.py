"""Atomic saves (garbi_hil.io.atomic.atomic_save), used by save_policy (so garbi-agent --checkpoint,
garbi-train and garbi-log extract-policy), garbi-log recover, export and plot: a FIFO, a
device node, a socket or a directory where the file would go is refused, never replaced or
written into; a saver that is killed leaves a recognisable temporary file, which the next
save of the same target removes."""

from __future__ import annotations

import os
import signal
import socket
import stat
import subprocess
import sys
import textwrap

import mcap_files as mf
import numpy as np
import pytest

from garbi_hil.contract import log_topics as topics
from garbi_hil.core import policy as mlp
from garbi_hil.io.policy_file import Policy, load_policy, save_policy
from garbi_hil.review import cli

THETA = np.linspace(-1, 1, mlp.PolicyShape().n_params)


def policy():
    return Policy(theta=THETA)


def small_learn_log(path):
    """Enough of a learn-mode log for every subcommand: one episode, one weight snapshot."""
    t = mf.T0
    rows = [(topics.EPISODE, {"event": "start", "episode": 0, "step": 0}, t),
            (topics.WEIGHTS, {"theta": list(THETA), "step": 0, "episode": 0}, t + 1),
            (topics.REWARD, {"step": 0, "event": "step"}, t + 2),
            (topics.EPISODE, {"event": "end", "episode": 0, "return": -3.0,
                                "success": False, "steps": 3, "step": 3}, t + 3)]
    return mf.write_json_log(path, rows, metadata={"garbi-agent": {"config": {"learn": True}}})


def special_files(tmp_path):
    """Non-regular files to save to: name -> path (a device node only where mknod works)."""
    out = {}
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    out["FIFO"] = fifo
    sock = tmp_path / "sock"
    server = socket.socket(socket.AF_UNIX)
    server.bind(str(sock))
    server.close()
    out["socket"] = sock
    device = tmp_path / "null"
    try:
        os.mknod(device, stat.S_IFCHR | 0o600, os.makedev(1, 3))  # like /dev/null
        out["character device"] = device
    except (PermissionError, OSError):
        pass
    directory = tmp_path / "dir.npz"
    directory.mkdir()
    out["directory"] = directory
    return out


def kinds(paths):
    return {name: stat.S_IFMT(os.lstat(p).st_mode) for name, p in paths.items()}


def no_temporaries(folder):
    return [p.name for p in folder.iterdir() if p.name.endswith(".tmp")] == []


@pytest.mark.timeout(30)
def test_save_policy_refuses_what_is_not_a_regular_file(tmp_path):
    targets = special_files(tmp_path)
    before = kinds(targets)
    for name, path in targets.items():
        with pytest.raises(OSError, match=f"exists and is a {name}, not a regular file"):
            save_policy(path, policy())
    assert kinds(targets) == before  # nothing replaced
    assert no_temporaries(tmp_path)
    # a symbolic link to a policy file is followed and kept
    real = save_policy(tmp_path / "real.npz", policy())
    link = tmp_path / "link.npz"
    link.symlink_to(real.name)
    save_policy(link, Policy(theta=-THETA))
    assert link.is_symlink() and np.array_equal(load_policy(real).theta, -THETA)


@pytest.mark.timeout(60)
def test_garbi_log_out_refuses_fifos_and_devices(tmp_path, capsys):
    log = small_learn_log(tmp_path / "dive.mcap")
    targets = special_files(tmp_path)
    targets.pop("directory")  # a directory --out has its own message (test_review_errors)
    before = kinds(targets)
    for what, path in targets.items():
        for command in (["recover", str(log), "--out", str(path)],
                        ["extract-policy", str(log), "--out", str(path)]):
            assert cli.main(command) == 2, command
            err = capsys.readouterr().err
            assert len(err.strip().splitlines()) == 1 and f"is a {what}" in err, err
            assert err.startswith("garbi-log: error: --out ")
    assert kinds(targets) == before and no_temporaries(tmp_path)
    # files written inside an --out folder: a FIFO where one would go is not written into
    for command, name in ((["export"], "agent.episode.csv"),
                          (["export", "--format", "tlog"], "dive.tlog"),
                          (["plot"], "returns.png")):
        folder = tmp_path / f"out-{name}"
        folder.mkdir()
        os.mkfifo(folder / name)
        argv = [command[0], str(log), "--out", str(folder), *command[1:]]
        if name == "dive.tlog":  # the log needs a MAVLink message to get that far
            log2 = mf.write_json_log(tmp_path / "dive.mcap", [
                (topics.mavlink_in("HEARTBEAT"), {"type": 12, "autopilot": 3, "base_mode": 0,
                                           "custom_mode": 0, "system_status": 3,
                                           "mavlink_version": 3, "_header": {
                                               "srcSystem": 1, "srcComponent": 1, "seq": 0,
                                               "msgId": 0, "signed": False}}, mf.T0)])
            argv[1] = str(log2)
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "is a FIFO" in err, err
        assert stat.S_ISFIFO(os.lstat(folder / name).st_mode)
        assert no_temporaries(folder)


SAVER = textwrap.dedent("""
    import sys, time
    from garbi_hil.io.atomic import atomic_save
    with atomic_save(sys.argv[1]) as handle:
        handle.write(b"half a policy")
        handle.flush()
        print("writing", flush=True)
        time.sleep(120)
""")


def start_saver(target):
    proc = subprocess.Popen([sys.executable, "-c", SAVER, str(target)], stdout=subprocess.PIPE,
                            text=True)
    line = proc.stdout.readline().strip()
    if line != "writing":
        proc.kill()
        proc.wait()
        pytest.fail(f"the saver did not start: {line!r}")
    return proc


@pytest.mark.timeout(60)
def test_a_killed_save_leaves_a_temporary_that_the_next_save_removes(tmp_path):
    target = tmp_path / "ckpt.npz"
    killed = start_saver(target)
    alive = start_saver(target)
    try:
        temps = sorted(p.name for p in tmp_path.iterdir())
        assert len(temps) == 2 and not target.exists()
        for name in temps:  # recognisable: .NAME.saving-XXXXXXXX.tmp
            assert name.startswith(".ckpt.npz.saving-") and name.endswith(".tmp"), name
        killed.send_signal(signal.SIGKILL)
        killed.wait(timeout=10)
        other = save_policy(tmp_path / "other.npz", policy())  # another target: not touched
        assert len([p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]) == 2
        save_policy(target, policy())
        left = [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
        assert len(left) == 1  # the killed saver's is gone; the live saver's is kept
        assert np.array_equal(load_policy(target).theta, THETA)
        assert load_policy(other)
    finally:
        alive.send_signal(signal.SIGKILL)
        alive.wait(timeout=10)
        if killed.poll() is None:
            killed.kill()
            killed.wait()
    save_policy(target, policy())  # now that one is stale too
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.npz", "other.npz"]


@pytest.mark.timeout(60)
def test_recover_removes_stale_temporaries_of_its_target(tmp_path, capsys):
    log = small_learn_log(tmp_path / "dive.mcap")
    target = tmp_path / "fixed.mcap"
    saver = start_saver(target)
    saver.send_signal(signal.SIGKILL)
    saver.wait(timeout=10)
    assert len(list(tmp_path.glob(".fixed.mcap.saving-*.tmp"))) == 1
    assert cli.main(["recover", str(log), "--out", str(target)]) == 0
    capsys.readouterr()
    assert list(tmp_path.glob(".fixed.mcap.saving-*.tmp")) == [] and target.is_file()
