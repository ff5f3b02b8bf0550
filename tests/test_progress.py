"""app.progress.Compiling: the compile line appears only for waits longer than its delay,
redraws on a terminal, is cleared when done, and is written once into a file."""

import io
import time

from physcap_jax.app.progress import COMPILE_NOTE, Compiling


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_short_wait_prints_nothing():
    out = io.StringIO()
    with Compiling("the simulator", stream=out, delay=0.5):
        pass
    assert out.getvalue() == ""


def test_file_gets_one_line_and_the_time():
    out = io.StringIO()
    with Compiling("the simulator", stream=out, delay=0.0) as c:
        time.sleep(0.3)
    lines = out.getvalue().splitlines()
    assert lines[0] == f"compiling the simulator ({COMPILE_NOTE}) ..."
    assert lines[1].startswith("compiling the simulator: done in ")
    assert len(lines) == 2 and c.shown and 0.25 < c.elapsed < 5


def test_terminal_line_redraws_and_is_cleared():
    out = _Tty()
    with Compiling("the tracker", stream=out, delay=0.0, interval=0.05, note=""):
        time.sleep(0.3)
    text = out.getvalue()
    draws = [d for d in text.split("\r") if d.strip()]
    assert len(draws) >= 3 and all("compiling the tracker" in d for d in draws)
    assert text.endswith("\r") and text.rstrip("\r").split("\r")[-1].strip() == ""


def test_disabled_and_stop_twice():
    out = io.StringIO()
    c = Compiling("x", enabled=False, stream=out, delay=0.0).start()
    time.sleep(0.05)
    assert c.stop() >= 0.04 and c.stop() == c.elapsed and out.getvalue() == ""


def test_compile_then_bar_hands_over_at_the_first_unit():
    """The compile line shows until the first unit is done, then the bar takes over."""
    from physcap_jax.app.progress import compile_then_bar

    out = io.StringIO()
    with compile_then_bar("the solver", 3, "fit", stream=out) as update:
        time.sleep(0.7)  # the first unit's compilation: longer than the line's delay
        assert "compiling the solver" in out.getvalue()
        update(1)
        update(2)
    text = out.getvalue()
    assert text.count("compiling the solver") == 2  # the line and its "done in"
    assert text.index("done in") < text.index("fit:") and "/3 [" in text
