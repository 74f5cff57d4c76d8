"""Issue 11: every bad input ends in ONE line naming the file (or flag), the field and the rule,
and exit code 2; never a traceback, never a silent fallback.

Most cases run the real console entry point (`fiedler.agent.cli.main.main`) in this process with
sys.argv set, so the whole case list stays fast; a few run the installed `fiedler` script in a
subprocess to prove the same from outside. Every case fails if the old behaviour comes back
(a traceback, a multi-line dump, exit 0 or 1, or a value silently used).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fiedler.agent.cli.main import main

REPO = Path(__file__).resolve().parents[1]
FORMATION = REPO / "configs" / "formation.yaml"
FIEDLER = Path(sys.executable).with_name("fiedler")


@pytest.fixture
def run_cli(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path):
    """fiedler ARGS in this process, in tmp_path: (exit code, stdout, stderr)."""
    monkeypatch.chdir(tmp_path)

    def run(*args: str) -> tuple[int, str, str]:
        monkeypatch.setattr(sys, "argv", ["fiedler", *args])
        with pytest.raises(SystemExit) as exc:
            main()
        out, err = capsys.readouterr()
        code = exc.value.code
        return (code if isinstance(code, int) else 1), out, err

    return run


def one_error_line(code: int, err: str, *fragments: str) -> str:
    """The contract: exit 2 and exactly one line `error: ...` holding every fragment."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, f"exit {code}, stderr: {err}"
    assert "Traceback" not in err
    assert len(lines) == 1, f"expected one line, got {len(lines)}:\n{err}"
    assert lines[0].startswith("error: "), lines[0]
    for f in fragments:
        assert f in lines[0], f"{f!r} not in {lines[0]!r}"
    return lines[0]


def variant(tmp_path: Path, name: str, old: str, new: str, *, append: str = "") -> Path:
    text = FORMATION.read_text()
    if old:
        assert old in text, old
        text = text.replace(old, new)
    p = tmp_path / name
    p.write_text(text + append)
    return p


# --------------------------------------------------------------------------- config files
NON_UTF8_COMMANDS = [
    ("simulate",), ("run",), ("config", "validate"), ("agent", "--id", "1"),
    ("bridge", "--id", "1"), ("mocap",), ("record", "--out", "x.mcap"), ("vicon-emulator",),
    ("virtual-create", "--id", "1"),
]


@pytest.mark.parametrize("cmd", NON_UTF8_COMMANDS, ids=lambda c: c[0] + "-" + c[-1])
def test_non_utf8_config_is_one_line_for_every_command(run_cli, tmp_path: Path,
                                                       cmd: tuple[str, ...]) -> None:
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes("name: caf\xe9\nrobots: []\n".encode("latin-1"))
    args = [cmd[0], *cmd[1:2], str(bad), *cmd[2:]] if cmd[0] == "config" else \
        [cmd[0], str(bad), *cmd[1:]]
    code, _, err = run_cli(*args)
    one_error_line(code, err, "latin1.yaml", "not UTF-8", "line 1")


def test_duplicate_yaml_key_is_refused_not_merged(run_cli, tmp_path: Path) -> None:
    # Appending a second control block used to replace the whole first block with defaults.
    p = variant(tmp_path, "dup.yaml", "", "", append="control: {k_c: 2.0}\n")
    code, _, err = run_cli("simulate", str(p))
    one_error_line(code, err, "dup.yaml", "duplicate key 'control'", "first at line")


@pytest.mark.parametrize("value, rule", [
    ("true", "expected a number, got the boolean true"),
    ('"1.0"', "expected a number, got the string '1.0'"),
])
def test_gain_is_not_coerced_from_bool_or_string(run_cli, tmp_path: Path, value: str,
                                                 rule: str) -> None:
    p = variant(tmp_path, "k.yaml", "k_f: 1.0", f"k_f: {value}")
    code, _, err = run_cli("config", "validate", str(p))
    one_error_line(code, err, "k.yaml", "control.k_f", rule)


def test_integers_still_welcome_in_float_fields(run_cli, tmp_path: Path) -> None:
    p = variant(tmp_path, "int.yaml", "k_f: 1.0", "k_f: 1")
    code, out, _ = run_cli("config", "validate", str(p))
    assert code == 0 and "ok" in out


def test_avoidance_radius_beyond_sensing_radius_is_refused(run_cli, tmp_path: Path) -> None:
    p = variant(tmp_path, "R.yaml", "R: 0.7", "R: 3.0")
    code, _, err = run_cli("simulate", str(p))
    one_error_line(code, err, "R.yaml", "control", "R (3.0) must be < rho2 (2.3)")


def test_rho1_above_rho2_names_the_rule_without_dumping_the_control_dict(
        run_cli, tmp_path: Path) -> None:
    p = variant(tmp_path, "rho.yaml", "rho1: 0.7", "rho1: 2.5")
    code, _, err = run_cli("simulate", str(p))
    line = one_error_line(code, err, "rho.yaml", "rho1 (2.5) must be < rho2 (2.3)")
    assert "k_c" not in line and "{" not in line


@pytest.mark.parametrize("edit, fragments", [
    (("duration_s: 20.0", "duration_s: 1e12"), ("duration_s", "less than or equal to 86400")),
    (("duration_s: 20.0", "duration_s: .inf"), ("duration_s", "finite")),
    (("duration_s: 20.0", "duration_s: 20.0\nrate_hz: 1e9"), ("rate_hz", "1000")),
    (("duration_s: 20.0", "duration_s: 86400\nrate_hz: 1000"), ("ticks", "at most 1,000,000")),
    (("duration_s: 20.0", "duration_s: 20.0\nbridge: {deadman_s: 5}"),
     ("bridge.deadman_s", "less than or equal to 1")),
    (("R: 0.7", "R: 700"), ("control.R", "less than or equal to 100")),
])
def test_physical_bounds_in_the_yaml(run_cli, tmp_path: Path, edit: tuple[str, str],
                                     fragments: tuple[str, ...]) -> None:
    # rate_hz 1e9 used to make numpy try to allocate 745 GiB
    p = variant(tmp_path, "b.yaml", *edit)
    code, _, err = run_cli("simulate", str(p))
    one_error_line(code, err, "b.yaml", *fragments)


def test_estimator_gains_one_line(run_cli, tmp_path: Path) -> None:
    p = variant(tmp_path, "g.yaml", "state_every: 4", "state_every: 1",
                append="estimator: {kind: yang, k1: 1.0}\n")
    code, _, err = run_cli("config", "validate", str(p))
    one_error_line(code, err, "g.yaml", "estimator", "k1/k2 = 0.5 must exceed")


def test_empty_config_file(run_cli, tmp_path: Path) -> None:
    (tmp_path / "empty.yaml").write_text("")
    code, _, err = run_cli("simulate", "empty.yaml")
    one_error_line(code, err, "empty.yaml", "the file is empty")


def test_config_that_is_a_directory(run_cli, tmp_path: Path) -> None:
    code, _, err = run_cli("simulate", str(tmp_path))
    one_error_line(code, err, "is a directory")


def test_unknown_config_name_lists_the_shipped_ones(run_cli) -> None:
    code, _, err = run_cli("simulate", "no_such_experiment")
    one_error_line(code, err, "no_such_experiment", "formation", "fiedler config list")


# --------------------------------------------------------------------------- simulate flags
@pytest.mark.parametrize("flags, fragments", [
    (("--duration", "inf"), ("--duration inf", "duration_s", "finite")),
    (("--duration", "1e9"), ("--duration", "duration_s", "86400")),
    (("--duration", "-1"), ("--duration -1", "duration_s", "greater than 0")),
    (("--seed", "-1"), ("--seed -1", "seed", "greater than or equal to 0")),
    (("--duration", "0.001"), ("--duration 0.001", "need at least one tick")),  # IndexError
])
def test_simulate_overrides_are_validated_like_the_file(run_cli, flags: tuple[str, ...],
                                                        fragments: tuple[str, ...]) -> None:
    code, _, err = run_cli("simulate", str(FORMATION), *flags)
    one_error_line(code, err, "formation.yaml", *fragments)


def test_simulate_out_paths(run_cli, tmp_path: Path) -> None:
    code, _, err = run_cli("simulate", "formation", "--out", "/proc/nope/o.mcap")
    one_error_line(code, err, "--out /proc/nope/o.mcap", "cannot create the folder /proc/nope")
    (tmp_path / "d").mkdir()
    code, _, err = run_cli("simulate", "formation", "--out", "d")
    one_error_line(code, err, "--out d", "is a directory")
    code, _, err = run_cli("simulate", "formation", "--out", "/proc/o.mcap")
    one_error_line(code, err, "--out /proc/o.mcap", "cannot write there")
    code, _, err = run_cli("simulate", "formation", "--out", "/dev/null")  # was a traceback
    one_error_line(code, err, "--out /dev/null", "not a regular file")
    assert not (tmp_path / "out").exists()  # nothing was simulated or written


def test_simulate_creates_a_missing_output_folder(run_cli, tmp_path: Path) -> None:
    code, _, err = run_cli("simulate", "section3_logdet", "--duration", "0.5", "-q",
                           "--no-report", "--out", "a/b/c.mcap")
    assert code == 0, err
    assert (tmp_path / "a" / "b" / "c.mcap").stat().st_size > 0


# --------------------------------------------------------------------------- report
def test_a_run_that_ends_before_the_release_hold_says_so_and_fails(run_cli, tmp_path) -> None:
    """Issue 18: a 0.5 s formation run held 9 s (the paper's timing) moved nobody. It is
    announced before it starts and fails `released` with the reason, instead of exiting 0
    with released=True."""
    shipped = Path(__file__).resolve().parents[1] / "configs" / "formation.yaml"
    held = tmp_path / "held.yaml"
    held.write_text(shipped.read_text() + "release: {hold_s: 9.0}\n")
    code, out, err = run_cli("simulate", str(held), "--duration", "0.5", "--no-report",
                             "--out", "short.mcap")
    assert code == 1, (out, err)
    text = out + err
    assert "note: the experiment ends at 0.5 s, before release.hold_s = 9 s" in text
    assert text.index("note: the experiment ends") < text.index("simulated in")
    assert "failed: released" in text and "released: the log ends at 0.5 s" in text


def test_report_paths(run_cli, tmp_path: Path) -> None:
    code, _, err = run_cli("report", str(tmp_path))
    one_error_line(code, err, "is a directory, not an MCAP file")
    code, _, err = run_cli("simulate", "section3_logdet", "--duration", "0.5", "-q",
                           "--no-report", "--out", "r.mcap")
    assert code == 0, err
    (tmp_path / "file").write_text("x")
    code, _, err = run_cli("report", "r.mcap", "--out", "file")
    one_error_line(code, err, "--out file", "exists and is not a directory")
    code, _, err = run_cli("report", "r.mcap", "--out", "new/folder")
    assert code == 0, err
    assert (tmp_path / "new" / "folder" / "metrics.json").is_file()


# --------------------------------------------------------------------------- runtime flags
@pytest.mark.parametrize("args, fragments", [
    (("bridge", "formation", "--id", "1", "--deadman", "-1"),
     ("--deadman -1", "bridge.deadman_s", "greater than 0")),
    (("bridge", "formation", "--id", "1", "--deadman", "0"),
     ("--deadman 0", "bridge.deadman_s", "greater than 0")),
    (("bridge", "formation", "--id", "1", "--deadman", "1e9"),
     ("--deadman", "bridge.deadman_s", "less than or equal to 1")),
    (("bridge", "formation", "--id", "1", "--backend", "loopback", "--model", "create3"),
     ("fiedler bridge", "--model", "'create3' is not one of 'create1', 'create2'")),
    (("bridge", "formation", "--id", "1", "--backend", "loopback", "--model", "create2"),
     ("--model", "for --backend create")),
    (("bridge", "formation", "--id", "1", "--backend", "virtual-create"),
     ("--backend", "'virtual-create' is not one of 'loopback', 'create'")),
    (("bridge", "formation", "--id", "9"), ("--id 9", "ids are [1, 2, 3, 4, 5, 6]")),
    (("agent", "formation", "--id", "1", "--log-level", "bogus"),
     ("--log-level", "'bogus' is not one of")),
    (("vicon-emulator", "formation", "--occlusion-style", "bogus"),
     ("--occlusion-style", "'bogus' is not one of 'omit', 'zeros'")),
    (("vicon-emulator", "formation", "--swap", "create1:create1:1:2"),
     ("create1:create1", "cannot swap with itself")),
    (("vicon-emulator", "formation", "--host", "not_a_host"),
     ("--host not_a_host", "cannot resolve")),
    (("vicon-emulator", "formation", "--duration", "-2"), ("--duration -2", "(0, 86400]")),
    (("vicon-emulator", "formation", "--latency-s", "1e9"),
     ("fiedler vicon-emulator: ", "--latency-s", "less than or equal to 1")),
    (("mocap", "formation", "--duration", "-5"), ("--duration -5", "(0, 86400]")),
    (("mocap", "formation", "--source", "datastream"),
     ("--source datastream", "--host", "mocap.datastream.hostname")),
    (("mocap", "formation", "--source", "replay"), ("--source replay needs --file",)),
    (("mocap", "formation", "--source", "bogus"), ("--source", "'bogus' is not one of")),
    (("run", "formation", "--duration", "-1"), ("--duration -1", "duration_s", "greater than 0")),
    (("run", "formation", "--backend", "create"), ("--backend", "is not one of")),
    (("run", "formation", "--clock", "lockstep", "--mocap", "vicon-udp"),
     ("--clock lockstep needs --backend loopback --mocap sim",)),
    (("record", "formation", "--out", "/proc/x/y.mcap"),
     ("--out /proc/x/y.mcap", "cannot create the folder /proc/x")),
    (("run", "formation", "--out", "/proc/x/y.mcap"),
     ("--out /proc/x/y.mcap", "cannot create the folder /proc/x")),
    (("virtual-create", "--link", "/nonexistent-folder/vc"),
     ("--link /nonexistent-folder/vc", "does not exist")),
    (("virtual-create", "formation"), ("CONFIG and --id go together",)),
    (("agent", "formation", "--id", "1", "--listen", "tcp/127.0.0.1:99999"),
     ("listen endpoint 'tcp/127.0.0.1:99999'", "port in 0..65535")),
    (("agent", "formation", "--id", "1", "--connect", "nonsense"),
     ("connect endpoint 'nonsense'", "<protocol>/<address>")),
    (("simulate", "formation", "--bogus"), ("No such option: --bogus",)),
])
def test_runtime_flags(run_cli, args: tuple[str, ...], fragments: tuple[str, ...]) -> None:
    code, _, err = run_cli(*args)
    line = one_error_line(code, err, *fragments)
    assert ".rs:" not in line and "Json5Err" not in line


def test_vicon_udp_port_out_of_range_in_the_yaml(run_cli, tmp_path: Path) -> None:
    p = variant(tmp_path, "vp.yaml", "name: formation",
                "name: formation\nmocap: {vicon_udp: {port: 99999}}")
    code, _, err = run_cli("mocap", str(p), "--source", "vicon-udp")  # was an OverflowError
    one_error_line(code, err, "mocap.vicon_udp.port 99999", "0..65535")


def test_run_refuses_a_missing_zenoh_config_before_it_spawns_anything(
        run_cli, tmp_path: Path) -> None:
    p = variant(tmp_path, "zc.yaml", "name: formation",
                "name: formation\nruntime: {zenoh_config: missing.json5}")
    code, _, err = run_cli("run", str(p), "--out", "o/x.mcap")
    one_error_line(code, err, "missing.json5", "cannot read Zenoh config")
    assert not (tmp_path / "o").exists()


def test_run_duration_refused_before_any_process_starts(run_cli, tmp_path: Path) -> None:
    # It used to start 14 processes, write an empty report and exit 0.
    t0 = time.monotonic()
    code, _, err = run_cli("run", "formation", "--duration", "-1")
    one_error_line(code, err, "--duration -1")
    assert not (tmp_path / "out").exists() and not (tmp_path / "runs").exists()
    assert time.monotonic() - t0 < 10.0  # no child was started and waited for


def test_run_refuses_estimator_gains_before_it_spawns_anything(run_cli, tmp_path: Path) -> None:
    # It used to spawn everything and die after 40 s with the reason only in agent-N.log.
    p = variant(tmp_path, "g.yaml", "state_every: 4", "state_every: 1",
                append="estimator: {kind: yang, k1: 1.0}\n")
    code, _, err = run_cli("run", str(p), "--out", "o/x.mcap")
    one_error_line(code, err, "g.yaml", "estimator gains rejected", "k1/k2")
    assert not (tmp_path / "o").exists()


def test_virtual_create_link_onto_a_directory_leaves_no_tmp_link(run_cli,
                                                                  tmp_path: Path) -> None:
    d = tmp_path / "adir"
    d.mkdir()
    code, _, err = run_cli("virtual-create", "--link", str(d))
    one_error_line(code, err, f"--link {d}", "is a directory")
    assert list(tmp_path.glob("*.tmp")) == [] and list(d.iterdir()) == []


def test_virtual_create_shell_cleans_up_when_the_link_cannot_be_made(tmp_path: Path) -> None:
    """Below the CLI check: the shell itself leaves no dangling `*.tmp -> /dev/pts/N`."""
    from fiedler.bridge.virtual_create import VirtualCreate, VirtualCreateShell

    d = tmp_path / "adir"
    d.mkdir()
    (d / "x").write_text("not empty")  # replace() cannot put a link over a non-empty dir
    before = set(os.listdir("/proc/self/fd"))
    with pytest.raises(OSError):
        VirtualCreateShell(VirtualCreate("create1"), link=d)
    assert not (tmp_path / "adir.tmp").exists() and not (tmp_path / "adir.tmp").is_symlink()
    assert set(os.listdir("/proc/self/fd")) <= before  # the pty's two fds were closed


def test_zenoh_listen_port_in_use_is_one_line(run_cli) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code, _, err = run_cli("agent", "formation", "--id", "1",
                               "--listen", f"tcp/127.0.0.1:{port}")
    line = one_error_line(code, err, "cannot open Zenoh session", "Address already in use",
                          "another process listens there")
    assert ".rs" not in line and "cargo" not in line


def test_bad_zenoh_json5_is_one_line(run_cli, tmp_path: Path) -> None:
    z = tmp_path / "z.json5"
    z.write_text('{mode: "bogus"}')
    code, _, err = run_cli("agent", "formation", "--id", "1", "--zenoh-config", str(z))
    line = one_error_line(code, err, "unknown variant `bogus`")
    assert "Json5Err" not in line and ".rs" not in line


# --------------------------------------------------------------------------- conventions
def test_version_and_config_commands(run_cli) -> None:
    from importlib.metadata import version

    code, out, _ = run_cli("--version")
    assert code == 0 and out.strip() == f"fiedler {version('fiedler')}"
    code, out, _ = run_cli("config", "list")
    names = [ln.split()[0] for ln in out.splitlines()]
    assert code == 0 and {"formation", "dragged", "section3_logdet"} <= set(names)
    code, out, _ = run_cli("config", "show", "formation")
    assert code == 0 and out == FORMATION.read_text()
    code, out, _ = run_cli("config", "validate", "formation", "dragged")
    assert code == 0 and out.count(": ok (") == 2


def test_every_command_takes_v_and_q_and_lists_its_choices() -> None:
    import typer
    from fiedler.agent.cli.main import app

    root = typer.main.get_command(app)
    choices = {"clock": "<realtime|lockstep>", "model": "<create1|create2>",
               "log_level": "<debug|info|warning|error>", "occlusion_style": "<omit|zeros>",
               "source": "<sim|vicon-udp|replay|datastream>", "mocap": "<sim|vicon-udp>"}
    def commands(group: object, prefix: str = "") -> list[tuple[str, object]]:
        out = []
        for name, cmd in group.commands.items():  # type: ignore[attr-defined]
            if hasattr(cmd, "commands"):  # a group (typer vendors click: no isinstance)
                if name != "config":  # config list/show/schema print data: their output is all
                    out += commands(cmd, f"{prefix}{name} ")
            else:
                out.append((f"{prefix}{name}", cmd))
        return out

    for name, cmd in commands(root):
        opts = {o for p in cmd.params for o in p.opts}
        assert {"-v", "--verbose", "-q", "--quiet"} <= opts, name
        ctx = cmd.make_context(name, ["formation", "--id", "1"] if name in (
            "agent", "bridge") else ["formation"], resilient_parsing=True)
        for p in cmd.params:
            if p.name in choices:
                assert p.display_type(ctx) == choices[p.name], (name, p.name)  # type: ignore[attr-defined]
    backends = {n: next(p for p in root.commands[n].params if p.name == "backend")  # type: ignore[attr-defined]
                for n in ("run", "bridge")}
    ctx = root.commands["run"].make_context("run", ["x"], resilient_parsing=True)  # type: ignore[attr-defined]
    assert backends["run"].display_type(ctx) == "<loopback|virtual-create>"  # type: ignore[attr-defined]
    assert backends["bridge"].display_type(ctx) == "<loopback|create>"  # type: ignore[attr-defined]
    run = root.commands["run"]  # type: ignore[attr-defined]
    rep = next(p for p in run.params if p.name == "report")
    assert rep.opts == ["--report"] and rep.secondary_opts == ["--no-report"]


def test_the_console_script_prints_one_line_not_a_traceback(tmp_path: Path) -> None:
    """The installed script, from outside: the same one line, exit 2."""
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(b"\xff\xfe")
    proc = subprocess.run([str(FIEDLER), "simulate", str(bad)], capture_output=True, text=True,
                          cwd=tmp_path, timeout=60)
    one_error_line(proc.returncode, proc.stderr, "bad.yaml", "not UTF-8")


def test_silence_watch_says_first_silent_and_again_once_each(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import logging

    from fiedler.agent.cli.common import EVENTS, SilenceWatch

    msgs: list[str] = []

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            msgs.append(record.getMessage())

    ev = logging.getLogger(EVENTS)
    monkeypatch.setattr(ev, "handlers", [Collect()])
    monkeypatch.setattr(ev, "propagate", False)
    monkeypatch.setattr(ev, "level", logging.INFO)
    t = [0.0]
    w = SilenceWatch("mocap: vicon-udp", 1.0, clock=lambda: t[0])
    w.check()  # nothing seen yet: nothing to say (the "waiting for" line says it)
    w.seen("3 subjects")
    for t[0] in (0.5, 0.99, 1.0, 1.5, 2.0):  # silent from 1.0 s on: said once
        w.check()
    t[0] = 2.5
    w.seen()
    w.seen()
    assert msgs == ["mocap: vicon-udp: first data (3 subjects)",
                    "mocap: vicon-udp: silent for 1.0 s",
                    "mocap: vicon-udp: data again after a 2.5 s gap"]
