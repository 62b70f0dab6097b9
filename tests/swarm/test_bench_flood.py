"""`swarm bench flood`'s sender runs at the nice it is given, as the kernel weighs it against the swarm.

Where the kernel shares the CPU fairly between sessions (autogroup), a process's own nice only counts inside its
session: the sender needs a session of its own at that nice, or its "nice 19" is a full session's share.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from bench.flood import at_nice

PROBE = ("import os; print(os.getsid(0), os.getpriority(os.PRIO_PROCESS, 0)); "
         "print(open('/proc/self/autogroup').read() if os.path.exists('/proc/self/autogroup') else '')")


def _probe(preexec) -> tuple[int, int, int, str]:
    child = subprocess.Popen([sys.executable, "-c", PROBE], stdout=subprocess.PIPE, text=True, preexec_fn=preexec)
    out, _ = child.communicate(timeout=30)
    assert child.returncode == 0
    first, group = (out.splitlines() + ["", ""])[:2]
    sid, nice = (int(word) for word in first.split())
    return child.pid, sid, nice, group.strip()


def test_the_sender_has_its_own_session_at_its_nice() -> None:
    pid, sid, nice, group = _probe(lambda: at_nice(19))
    assert sid == pid  # a session of its own
    assert nice == 19
    mine = Path("/proc/self/autogroup")
    if mine.exists():
        assert group.endswith("nice 19"), group
        # Not the test's own group. A process in the kernel's default group (a container's first session, say)
        # reads an empty line here: that is a group too, and not the sender's.
        assert group.split()[0] != (mine.read_text().split() or ["(default group)"])[0]


def test_a_plain_nice_stays_in_the_parents_session() -> None:
    # What the sender did before: nice 19 in the parent's session (and so, with autogroup, the parent's share).
    pid, sid, nice, group = _probe(lambda: os.nice(19))
    assert sid == os.getsid(0) != pid
    assert nice == 19
    mine = Path("/proc/self/autogroup")
    if mine.exists():
        assert group == mine.read_text().strip()
