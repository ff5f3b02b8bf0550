"""Output paths of every `physcap` command are checked before any work.

Each command that writes gets, in turn, a regular file where it needs a directory, a path
under a regular file, a directory where it needs a file, and (when the tests do not run
as root, which may write anywhere) a directory without write permission. Each must exit
with status 2 and one line on stderr naming the option, the path and why, write nothing,
and never reach the JAX set-up or the command's work (`_set_up_jax` is replaced by a
function that fails the test). The checks run before anything heavy is imported, so
these tests take milliseconds.
"""

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pytest

from physcap_jax.cli import args as cli_args
from physcap_jax.cli import main as cli_main

ROOT = os.geteuid() == 0 if hasattr(os, "geteuid") else False
as_user = pytest.mark.skipif(ROOT, reason="root may write into a read-only directory")

# argv templates: {out} is the bad output path, {d} the test's directory (inputs need not
# exist: the output check comes first)
DIR_COMMANDS = {
    "simulate": ["simulate", "{d}/scene.yaml", "--out", "{out}"],
    "demo": ["demo", "--out", "{out}", "--quick"],
    "demo --scene": ["demo", "--scene", "--out", "{out}", "--quick"],
    "retarget": ["retarget", "{d}/clip.bvh", "--out", "{out}"],
    "silhouettes": ["silhouettes", "{d}/video.mp4", "--out", "{out}"],
    "render": ["render", "{d}/motion.npz", "--camera", "{d}/camera.json", "--out", "{out}"],
    "export --out": ["export", "{d}/motion.npz", "--out", "{out}"],
    "replay": ["replay", "{d}/controller.json", "--out", "{out}"],
    "push-test": ["push-test", "{d}/controller.json", "--out", "{out}"],
    "track": ["track", "{d}/capture", "--out", "{out}"],
    "capture": ["capture", "--mocap", "{d}/clip.bvh", "--out", "{out}"],
    "capture CAPTURE": ["capture", "{d}/capture", "--out", "{out}"],
}
FILE_COMMANDS = {
    "export --bvh": ["export", "{d}/motion.npz", "--bvh", "{out}.bvh"],
    "export --glb": ["export", "{d}/motion.npz", "--glb", "{out}.glb"],
    "export --mp4": ["export", "{d}/motion.npz", "--mp4", "{out}.mp4"],
    "calibrate --out": ["calibrate", "{d}/points.json", "--width", "64", "--height", "48",
                        "--out", "{out}.json"],
    "calibrate --qualisys": ["calibrate", "--qualisys", "{d}/Calib.qca.txt", "--out",
                             "{out}.json"],
    "plot --out": ["plot", "{d}/motion.npz", "--out", "{out}.png"],
}


@pytest.fixture
def no_work(monkeypatch):
    """Fails the test if a command gets past its output check."""

    def fail(args):
        raise AssertionError(f"physcap {args.command}: work started despite a bad output")

    monkeypatch.setattr(cli_main, "_set_up_jax", fail)


def _tree(d: Path) -> dict:
    """Every path under d with its mode and content (what 'nothing written' compares)."""
    out = {}
    for p in sorted(d.rglob("*")):
        st = p.lstat()
        out[str(p.relative_to(d))] = (st.st_mode, p.read_bytes() if p.is_file() else None)
    return out


def _bad_path(d: Path, kind: str) -> tuple[str, str]:
    """(output path, a phrase the message must contain)."""
    (d / "afile").write_text("keep me\n")
    if kind == "a file":
        return str(d / "afile"), "is a file, not a directory"
    if kind == "under a file":
        return str(d / "afile" / "sub"), f"{d / 'afile'} is a file, not a directory"
    if kind == "a directory":
        (d / "adir.bvh").mkdir()
        (d / "adir.glb").mkdir()
        (d / "adir.mp4").mkdir()
        (d / "adir.json").mkdir()
        (d / "adir.png").mkdir()
        return str(d / "adir"), "is a directory, not a file"
    if kind == "unwritable":
        ro = d / "readonly"
        ro.mkdir()
        ro.chmod(0o555)
        return str(ro / "sub"), "not writable"
    raise AssertionError(kind)


def _run(argv: list[str], capsys) -> tuple[int, list[str]]:
    rc = cli_main.main(argv)
    cap = capsys.readouterr()
    assert cap.out == ""
    return rc, cap.err.strip().splitlines()


@pytest.mark.parametrize("kind", ["a file", "under a file",
                                  pytest.param("unwritable", marks=as_user)])
@pytest.mark.parametrize("command", list(DIR_COMMANDS))
def test_bad_output_directory(tmp_path, capsys, no_work, command, kind):
    out, why = _bad_path(tmp_path, kind)
    before = _tree(tmp_path)
    argv = [a.format(out=out, d=tmp_path) for a in DIR_COMMANDS[command]]
    rc, err = _run(argv, capsys)
    assert rc == 2
    assert len(err) == 1, err
    assert err[0].startswith(f"physcap {argv[0]}: error: --out {out}: "), err[0]
    assert why in err[0]
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("kind", ["a directory", "under a file",
                                  pytest.param("unwritable", marks=as_user)])
@pytest.mark.parametrize("command", list(FILE_COMMANDS))
def test_bad_output_file(tmp_path, capsys, no_work, command, kind):
    out, why = _bad_path(tmp_path, kind)
    before = _tree(tmp_path)
    argv = [a.format(out=out, d=tmp_path) for a in FILE_COMMANDS[command]]
    option = argv[argv.index(next(a for a in argv if a.startswith(out))) - 1]
    rc, err = _run(argv, capsys)
    assert rc == 2
    assert len(err) == 1, err
    assert err[0].startswith(f"physcap {argv[0]}: error: {option} {out}"), err[0]
    assert why in err[0]
    assert _tree(tmp_path) == before


def _leaf_parsers(parser, prefix=()):
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield " ".join(prefix), parser
    for a in subs:
        for name, sub in a.choices.items():
            yield from _leaf_parsers(sub, prefix + (name,))


def test_every_command_that_writes_checks_and_is_tested_here():
    # a new command with an output option needs a check= and a row in the tables above
    tested = {c.split()[0] for c in DIR_COMMANDS} | {c.split()[0] for c in FILE_COMMANDS}
    writers = set()
    for name, parser in _leaf_parsers(cli_main._parser()):
        if {a.dest for a in parser._actions} & {"out", "bvh", "glb", "mp4"}:
            writers.add(name)
            assert parser.get_default("check") is not None, f"{name}: no check="
    assert writers == tested, (writers ^ tested)
    assert {"simulate", "demo", "retarget", "silhouettes", "render", "export",
            "calibrate"} <= writers


def test_files_inside_the_output_directory(tmp_path, capsys, no_work):
    # simulate writes DIR/motion.npz: a directory of that name is caught at once too
    (tmp_path / "out" / "motion.npz").mkdir(parents=True)
    (tmp_path / "exp" / "m.bvh").mkdir(parents=True)
    before = _tree(tmp_path)
    rc, err = _run(["simulate", str(tmp_path / "s.yaml"), "--out", str(tmp_path / "out")],
                   capsys)
    assert rc == 2 and len(err) == 1
    assert f"{tmp_path / 'out' / 'motion.npz'} is a directory, not a file" in err[0]
    # export --out DIR derives DIR/<stem>.bvh: the same
    rc, err = _run(["export", str(tmp_path / "m.npz"), "--out", str(tmp_path / "exp")], capsys)
    assert rc == 2 and len(err) == 1
    assert err[0].endswith(f"--out {tmp_path / 'exp' / 'm.bvh'}: is a directory, not a file")
    assert _tree(tmp_path) == before


def test_good_paths_pass_the_check_and_create_nothing(tmp_path, capsys, monkeypatch):
    # with good paths the command gets to its work; the check itself creates nothing
    reached = []
    monkeypatch.setattr(cli_main, "_set_up_jax", lambda args: reached.append(args.command))
    (tmp_path / "old.bvh").write_text("an old export, replaced atomically\n")
    for argv in (["simulate", "missing.yaml", "--out", str(tmp_path / "new" / "deeper")],
                 ["export", "missing.npz", "--bvh", str(tmp_path / "old.bvh")],
                 ["calibrate", "missing.json", "--out", str(tmp_path / "c" / "camera.json")]):
        assert cli_main.main(argv) == 2  # the missing input, found by the work
        assert "missing" in capsys.readouterr().err
    assert reached == ["simulate", "export", "calibrate"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.bvh"]


@pytest.mark.parametrize("argv", [["simulate", "s.yaml", "--out", ""],
                                  ["export", "m.npz", "--bvh", ""],
                                  ["calibrate", "p.json", "--out", " "]])
def test_empty_output_path(capsys, no_work, argv):
    rc, err = _run(argv, capsys)
    assert rc == 2 and err == [f"physcap {argv[0]}: error: {argv[-2]}: the path is empty"]


def test_unwritable_message(tmp_path, monkeypatch):
    # the permission branch, also where the tests run as root: os.access says no
    monkeypatch.setattr(cli_args.os, "access", lambda p, mode: False)
    with pytest.raises(ValueError, match=r"^--out .*/x: .* is not writable \(permission "
                                         r"denied\)$"):
        cli_args.output_dir(tmp_path / "x")
    with pytest.raises(ValueError, match=r"^--bvh .*a\.bvh: .* is not writable"):
        cli_args.output_file(tmp_path / "a.bvh", "--bvh")


def test_one_line_at_the_file_descriptor_before_jax(tmp_path):
    # as a user runs it: a fresh process, stderr as the terminal shows it; the command fails
    # before JAX is even imported
    (tmp_path / "afile").write_text("x")
    code = ("import sys; from physcap_jax.cli.main import main; "
            "rc = main(sys.argv[1:]); print('jax imported:', 'jax' in sys.modules); "
            "sys.exit(rc)")
    out = subprocess.run(
        [sys.executable, "-c", code, "simulate", "configs/slope_passive.yaml",
         "--out", str(tmp_path / "afile" / "sub"), "--no-progress"],
        capture_output=True, text=True, timeout=60,
        cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 2 and out.stdout == "jax imported: False\n"
    assert out.stderr.splitlines() == [
        f"physcap simulate: error: --out {tmp_path / 'afile' / 'sub'}: "
        f"{tmp_path / 'afile'} is a file, not a directory"]
