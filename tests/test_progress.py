"""The progress display: tqdm's bar in a terminal with a width, lines every N seconds where
a bar cannot show (a zero-width terminal, ``COLUMNS=0``, stderr a file or a pipe)."""

from __future__ import annotations

import io
import os
import select
import struct
import sys

import pytest

from traced_rl.train.progress import LINE_EVERY_S, Progress, terminal_width

posix = pytest.mark.skipif(not sys.platform.startswith(("linux", "darwin")), reason="needs a pty")


@pytest.fixture
def terminal():
    """A pseudo-terminal: ``(set_columns, writer, read)``; what is written to ``writer`` comes back from ``read()``."""
    import fcntl
    import pty
    import termios

    master, slave = pty.openpty()
    writer = os.fdopen(slave, "w")

    def set_columns(columns: int) -> None:
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24 if columns else 0, columns, 0, 0))

    def read() -> bytes:
        # the kernel hands pty output to the master side from a work queue, so on a busy
        # machine it arrives late: read until nothing more comes for half a second
        writer.flush()
        os.set_blocking(master, False)
        out = b""
        while select.select([master], [], [], 0.5)[0]:
            try:
                chunk = os.read(master, 1 << 16)
            except BlockingIOError:
                continue
            if not chunk:
                break
            out += chunk
        return out

    yield set_columns, writer, read
    writer.close()
    os.close(master)


def test_without_a_terminal_a_line_at_the_first_status_then_one_per_interval_and_the_last_at_close():
    now = [0.0]
    out = io.StringIO()  # no terminal: as stderr sent to a file or a pipe
    progress = Progress(10, 2, stream=out, every=30.0, clock=lambda: now[0])
    assert progress.lines and progress.bar is None and out.getvalue() == ""
    now[0] = 4.0
    progress.show("warm-up: levels 3/50, steps_per_s=100")  # the first: at once, so a run shows it lives
    now[0] = 20.0
    progress.update(1)
    progress.show("steps_per_s=110")  # 16 s after the last line: none
    now[0] = 34.0
    progress.update(1)
    progress.show("steps_per_s=120")  # 30 s after it: a line; 2 updates in 34 s, 6 to go
    now[0] = 40.0
    progress.close()  # nothing new since: not repeated
    assert out.getvalue().splitlines() == [
        "progress: 20% 2/10 updates [00:04<?, ?update/s, warm-up: levels 3/50, steps_per_s=100]",
        "progress: 40% 4/10 updates [00:34<01:42, 17.00s/update, steps_per_s=120]",
    ]
    progress = Progress(10, 0, stream=out, clock=lambda: now[0])
    assert progress.every == LINE_EVERY_S
    progress.show("a")
    progress.update(3)
    now[0] += 1.0
    progress.close()  # three more updates since the last line: the last state is written
    assert out.getvalue().splitlines()[-1] == "progress: 30% 3/10 updates [00:01<00:02,  3.00update/s, a]"


@posix
def test_a_zero_width_terminal_gets_lines_and_one_with_a_width_gets_the_bar(terminal, monkeypatch):
    set_columns, writer, read = terminal
    monkeypatch.delenv("COLUMNS", raising=False)
    set_columns(0)  # a pty opened without a size (docker exec -t, some CI runners): tqdm's bar draws nothing
    assert terminal_width(writer) == 0
    progress = Progress(10, 0, stream=writer)
    assert progress.lines
    progress.show("steps_per_s=100")
    progress.close()
    # the pty turns "\n" into "\r\n"
    assert read() == b"progress: 0% 0/10 updates [00:00<?, ?update/s, steps_per_s=100]\r\n"

    set_columns(80)
    assert terminal_width(writer) == 80
    progress = Progress(10, 0, stream=writer)
    assert not progress.lines and progress.bar is not None
    progress.update(4)
    progress.show("steps_per_s=100")
    progress.close()
    drawn = read().decode()
    assert "40%" in drawn and "4/10" in drawn and "steps_per_s=100" in drawn and "\r" in drawn  # the bar, redrawn
    assert "progress:" not in drawn

    monkeypatch.setenv("COLUMNS", "0")  # said to have no width: lines, in an 80-column terminal too
    assert terminal_width(writer) == 0 and Progress(10, 0, stream=writer).lines
    monkeypatch.setenv("COLUMNS", "120")  # a width from the environment: the terminal's own is what tqdm draws in
    assert terminal_width(writer) == 80


def test_streams_that_are_no_terminal_have_no_width(tmp_path):
    with open(tmp_path / "stderr.txt", "w") as f:  # a cluster job's stderr file
        assert terminal_width(f) == 0
    assert terminal_width(io.StringIO()) == 0
    closed = open(tmp_path / "x.txt", "w")
    closed.close()
    assert terminal_width(closed) == 0  # isatty on a closed file raises ValueError
