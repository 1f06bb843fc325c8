"""Every shell command the README and the pages of docs/ show, run as written (or skipped with the reason it
cannot run in a test).

A command is a line of a fenced ``sh`` block (indented ones too, as in a numbered list). The commands run from
a scratch directory that looks like a fresh checkout after `make demo`: `deploy/` and `.venv` (the interpreter
running the tests) linked in, no `runs/`. Each command runs in bash after `. .venv/bin/activate`, like a reader
who followed the README. A command a page gains that this file does not know fails the test, so the pages
cannot drift from what is tested.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from protege.runtime.zconfig import wait_for_port
from protege.runtime.zconfig import LOOPBACK, free_port

from conftest import PACKAGE, wait_until

pytestmark = pytest.mark.source_tree  # the README is not in the wheel

README = PACKAGE / "README.md"
DOCS = PACKAGE / "docs"
VENV = Path(sys.prefix)

#: Appended to the README's launch command in the test, and why: 2 shared CPU cores. The sim, the vision server
#: and one sim-can robot carry every kind of traffic the watching commands show; the sim clock instead of
#: lockstep and a short join timeout let them run without the others (tests/test_team_e2e.py runs whole teams).
LAUNCH_EXTRAS = "--only sim,vision-main,clumsy --set clock.mode=sim --set clock.join_timeout=1"

#: Commands that cannot run inside a test, with the reason.
#: The command of the README's result table (docs/results.md).
HEADLINE = ("protege experiment deploy/teams/soccer.toml --in-process --seeds 1,2,3,4,5 --demos 6 --evals 10 --jobs 2 "
            "--baselines oracle")
SKIP = {
    "make demo": "runs the whole experiment for minutes (tests/test_experiment.py covers it in-process)",
    "make test": "runs this test suite",
    "make demo-full": "the full experiment: hours",
    "make team": "the whole default team for minutes (tests/test_team_e2e.py runs whole teams; the launch "
                 "command is run below, in part)",
    "make bench": "every benchmark, for minutes",
    "protege experiment deploy/teams/soccer.toml --quick": "what `make demo` runs",
    "protege experiment deploy/teams/soccer.toml --in-process": "the full protocol in one process, under vision: "
                                                                "an hour (tests/test_experiment.py runs it small)",
    "protege experiment deploy/teams/soccer.toml --in-process --truth": "the full protocol on truth poses: many "
                                                                        "minutes (`make demo-quick` is run below)",
    "protege experiment deploy/teams/soccer.toml --role tuning --in-process --jobs 2": "ten tuning seeds: hours "
                                                                                      "(tests/test_sweep.py runs "
                                                                                      "--jobs small)",
    "protege experiment deploy/teams/soccer.toml --cluster local": "the full protocol on a local Ray instance: "
                                                                  "hours (tests/test_sweep.py runs it small)",
    HEADLINE: "the headline run: about 40 min on 2 cores (tests/test_experiment.py runs the same protocol small)",
    "protege experiment deploy/teams/soccer-crowd.toml --in-process --seeds 1,2 --demos 6 --evals 10 --baselines "
    '""': "two seeds of the crowd team under vision: over an hour (tests/test_weak_skills.py checks the team and "
          "its two newcomers)",
    "protege experiment deploy/teams/soccer.toml --in-process --role tuning --seeds 101,102,103 --baselines '' "
    "--out runs/tune-base": "three tuning seeds under vision: about 50 min on one core "
                            "(tests/test_experiment.py reuses demonstrations small)",
    "protege experiment deploy/teams/soccer.toml --in-process --role tuning --seeds 101,102,103 --baselines '' "
    "--demonstrations-from runs/tune-base --set imitator.acting.value_half_life=8 --out runs/tune-half-life-8":
        "needs the run above; about 10 min on one core (tests/test_experiment.py reuses demonstrations small)",
    "protege experiment deploy/teams/soccer.toml --seeds 1,2 --demos 6 --evals 10 --baselines '' "
    "--out runs/cross-launched": "the launched cross-check: about an hour (tests/test_experiment.py runs a launched "
                                 "experiment small)",
    "protege experiment-compare runs/headline runs/cross-launched": "needs two long runs (tests/test_crosscheck.py "
                                                                    "runs it on two made ones)",
    "protege check-skill my_package.skills:Chaser": "my_package is the reader's own (tests/test_conformance.py "
                                                    "checks built-in and broken skills)",
}

#: Commands a test of this file runs as they are, by the test's name.
RUN_BY = {"make demo-quick": "test_make_demo_quick_ends_with_the_table_and_its_summary"}

#: Launches of the whole team with other settings (minutes each): `protege check` runs on the same team file and
#: `--set` overrides instead, so every setting they show is known and valid.
CHECKED_LAUNCHES = {
    "protege launch deploy/teams/soccer.toml --set episodes.count=40",
    "protege launch deploy/teams/soccer.toml --set imitator.state_path=runs/imitator.npz",
}

#: Commands that need no team and end by themselves: their exit code and what their output shows.
ALONE = {
    "protege can-dbc -o protege.dbc": (0, r"protege can-dbc: protege\.dbc"),
    "protege check deploy/teams/soccer.toml --set robots.tank.adapter=sim-can":
        (0, r"robot tank +body=tank +hat=2 +adapter=sim-can "),
    "protege check deploy/teams/soccer.toml --set robots.clumsy.adapter=socketcan --set "
    "'robots.clumsy.adapter_options={ channel = \"can0\" }'": (0, r'adapter=socketcan \{"channel": "can0"\}'),
    "protege check deploy/teams/soccer.toml --set robots.tank.adapter=sim-cn":
        (2, r"robots\.tank\.adapter: 'sim-cn' is not a known adapter .*did you mean 'sim-can'\?"),
    "protege calibrate-intrinsics --write-board board.png": (0, r"^wrote board\.png: charuco 7x5 squares of 30\.0 mm"),
    "protege calibrate-intrinsics --write-markers markers/": (0, r"^wrote 26 markers to markers/"),
    "protege secure init deploy/teams/soccer.toml --out runs/secure --host 127.0.0.1":
        (0, r"credentials for 9 identities in runs/secure"),
    "protege secure acl deploy/teams/soccer.toml": (0, r'"default_permission": "deny"'),
}

#: Long-running watchers: what their output shows once they work (they are then stopped with Ctrl-C).
WATCHERS = {
    "protege spy": r"protege/soccer/clock clock ",
    "protege spy 'protege/soccer/robot/*/pose'": r"protege/soccer/robot/clumsy/pose robot_pose .*'x': ",
    "protege hz 'protege/soccer/**'": r"^protege/soccer/clock +[0-9.]+ +0\.0[0-9]+ ",
    "python watch.py": r"protege/soccer/clock clock \{",
    "protege view": r"^protege view: http://127\.0\.0\.1:\d+/ ",
    "python -m can.logger -i protege -c soccer/clumsy": r"ID: *0*[0-9a-f]+",
    # on stderr: the team-wide bus names each robot's channel as it first hears it
    "python -m can.logger -i protege -c 'soccer/*' -f runs/soccer.asc --bus-kwargs robots=clumsy,imitator":
        r"robot clumsy is CAN channel 0 \(ASC/BLF channel 1\)",
    # the same, written for any team (docs/foxglove.md; tests/test_find_the_team.py runs them on small.toml)
    "protege spy 'robot/*/pose'": r"protege/soccer/robot/clumsy/pose robot_pose .*'x': ",
    "protege hz": r"^protege/soccer/clock +[0-9.]+ +0\.0[0-9]+ ",
    "python -m can.logger -i protege -c imitator": r"ID: *0*[0-9a-f]+",
    "protege foxglove": r"^protege foxglove: ws://127\.0\.0\.1:\d+ ",
}
#: README commands run with an argument added, and why: a fixed port would collide with whatever else listens there.
REWRITES = {"protege foxglove": "protege foxglove --port 0"}

#: Commands that end by themselves: what their output shows.
FINITE = {
    "protege nodes": r"^sim .*state=running",
    "protege keys": r"^protege/soccer/clock +clock +[0-9.]+  sim -> .*clumsy",
    "protege show clumsy": r"^clumsy: robot, running",
    "protege show sim": r"^  resolved config \(runs/latest/config/sim\.json",
    "protege replay runs/soccer.mcap --speed 2 --router tcp/127.0.0.1:7500": r"^protege replay: [1-9]\d* messages from",
}

#: Stopped with Ctrl-C once their stderr shows the first pattern; then their stdout shows the second.
RECORDERS = {
    "protege record -o runs/soccer.mcap": (r"record: [1-9]\d* messages on \d+ keys so far",
                                           r"^protege record: [1-9]\d* messages on \d+ keys in runs/soccer.mcap"),
    "protege record -o runs/team.mcap --camera jpeg": (r"record: [1-9]\d* messages on \d+ keys so far",
                                                       r"^protege record: [1-9]\d* messages on \d+ keys in runs/team"),
}

#: docs/foxglove.md's "Finding the team" block, which tests/test_find_the_team.py runs as written on its own team
#: (deploy/teams/small.toml, with --run-dir elsewhere); here only the commands it shares with the other pages run.
RUN_ON_SMALL_TEAM = {
    "protege launch deploy/teams/small.toml",
    "protege foxglove --snapshot runs/team.mcap -o runs/scene.png",
}

#: Started and left running until the end of the test (a router for the replay).
BACKGROUND = {"protege router --listen tcp/127.0.0.1:7500"}
#: The README's example port for the replay's router; the test takes a free one in its place (never a fixed port).
README_PORT = "7500"

ACTIVATE = ". .venv/bin/activate"
LAUNCH = "protege launch deploy/teams/soccer.toml"


def blocks(text: str, lang: str) -> list[str]:
    """The fenced code blocks of `text` in language `lang` (indented ones too: a block inside a list item)."""
    return re.findall(rf"^[ \t]*```{lang}\n(.*?)^[ \t]*```", text, flags=re.S | re.M)


def commands(block: str) -> list[str]:
    """The commands of a shell block: one a line, without their comments."""
    out = []
    for line in block.splitlines():
        command = re.sub(r"\s+#.*$", "", line).strip()
        if command and not command.startswith("#"):
            out.append(command)
    return out


def pages() -> list[Path]:
    """The pages whose commands are run: the README, then every page of docs/."""
    return [README, *sorted(DOCS.glob("*.md"))]


def readme_commands() -> list[str]:
    """Every command of every page, in page order (the README first), as a reader meets them."""
    return [c for page in pages() for b in blocks(page.read_text(), "sh") for c in commands(b)]


def watching_snippet() -> tuple[Path, str]:
    """The page with the `watch.py` snippet, and the snippet."""
    for page in pages():
        for b in blocks(page.read_text(), "python"):
            if b.startswith("# watch.py"):
                return page, b
    raise AssertionError("no page shows the watch.py snippet")


def test_every_readme_command_is_known_to_this_test():
    known = (set(SKIP) | set(RUN_BY) | CHECKED_LAUNCHES | RUN_ON_SMALL_TEAM | set(ALONE) | set(WATCHERS) | set(FINITE)
             | set(RECORDERS) | BACKGROUND | {ACTIVATE, LAUNCH})
    found = readme_commands()
    assert LAUNCH in found and ACTIVATE in found
    assert [c for c in found if c not in known] == []
    assert [c for c in known if c not in found] == [], "commands this file knows that no page shows any more"
    assert all(callable(globals().get(name)) for name in RUN_BY.values())


def test_the_readme_shows_the_two_commands_for_a_fresh_machine():
    assert [c for b in blocks(README.read_text(), "sh") for c in commands(b)][:2] == ["make demo", "make test"]


def test_the_watching_snippet_skips_camera_frames_and_decodes_msgpack():
    page, snippet = watching_snippet()
    assert '"/camera/" in' in snippet and "msgpack.unpackb" in snippet and "z_sub.py" not in page.read_text()


class _Shell:
    """A README command running in bash in the scratch checkout, its output collected as it comes."""

    def __init__(self, cwd: Path, command: str) -> None:
        self.command = command
        self.proc = subprocess.Popen(["bash", "-c", f"{ACTIVATE} && exec {command}"], cwd=cwd,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env={**_clean_env(), "PYTHONFAULTHANDLER": "1"}, start_new_session=True)
        self.out: list[str] = []
        self.err: list[str] = []
        self._threads = [threading.Thread(target=self._drain, args=(s, b), daemon=True)
                         for s, b in ((self.proc.stdout, self.out), (self.proc.stderr, self.err))]
        for t in self._threads:
            t.start()

    @staticmethod
    def _drain(stream, into: list[str]) -> None:
        for line in stream:
            into.append(line)

    def shows(self, pattern: str, err: bool = False) -> bool:
        return any(re.search(pattern, line) for line in list(self.err if err else self.out))

    def interrupt(self, timeout: float = 40.0) -> int:
        """Ctrl-C, as a reader stops a watcher; the exit code. A command still there after `timeout` is
        aborted (SIGABRT: with PYTHONFAULTHANDLER set, Python writes every thread's stack to stderr first),
        and the failure shows where it was stuck."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGABRT)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
            for t in self._threads:
                t.join(timeout=5)
            raise AssertionError(f"{self.command}: still running {timeout:g} s after Ctrl-C; its stacks:\n"
                                 + "".join(self.err)[-6000:]) from None
        finally:
            if self.proc.poll() is None:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
            for t in self._threads:
                t.join(timeout=5)

    def finish(self, timeout: float = 60.0) -> int:
        """Wait for a command that ends by itself, and for its last lines: its exit code."""
        code = self.proc.wait(timeout=timeout)
        for t in self._threads:
            t.join(timeout=5)
        return code

    def text(self) -> str:
        return "".join(self.out) + "".join(self.err)


def _state(url: str) -> dict:
    import json
    import urllib.request

    with urllib.request.urlopen(url + "state", timeout=5) as reply:
        return json.loads(reply.read())


def _clean_env() -> dict[str, str]:
    """The reader's environment: nothing that points at a router already (the tools must find the launch)."""
    env = {k: v for k, v in os.environ.items() if k not in ("PROTEGE_ROUTER", "ZENOH_CONFIG", "PROTEGE_TEAM")}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if not p.startswith(str(VENV)))
    env.pop("VIRTUAL_ENV", None)
    return env


@pytest.fixture(scope="module")
def checkout(tmp_path_factory):
    """A scratch directory like a fresh checkout after `make demo`, with the watching snippet saved as watch.py."""
    if not (VENV / "bin" / "activate").is_file():
        pytest.skip(f"the tests do not run in a virtual environment ({VENV} has no bin/activate)")
    root = tmp_path_factory.mktemp("checkout")
    (root / "deploy").symlink_to(PACKAGE / "deploy")
    (root / ".venv").symlink_to(VENV)
    (root / "Makefile").symlink_to(PACKAGE / "Makefile")
    (root / "watch.py").write_text(watching_snippet()[1])
    return root


@pytest.fixture
def scratch(tmp_path):
    """A fresh checkout of its own for commands that write files (nothing shared with the launched team's)."""
    if not (VENV / "bin" / "activate").is_file():
        pytest.skip(f"the tests do not run in a virtual environment ({VENV} has no bin/activate)")
    (tmp_path / "deploy").symlink_to(PACKAGE / "deploy")
    (tmp_path / ".venv").symlink_to(VENV)
    return tmp_path


def test_commands_that_need_no_team_do_what_the_pages_say(scratch):
    found = readme_commands()
    for command in [c for c in found if c in ALONE]:
        code, pattern = ALONE[command]
        shell = _Shell(scratch, command)
        got = shell.proc.wait(timeout=120)
        shell.interrupt()
        assert got == code and re.search(pattern, shell.text(), re.M), f"{command}: exit {got}\n{shell.text()[-3000:]}"
        assert "Traceback" not in shell.text(), shell.text()
    assert (scratch / "protege.dbc").read_text().startswith("VERSION")


def test_launches_with_other_settings_check_as_shown(scratch):
    for command in [c for c in readme_commands() if c in CHECKED_LAUNCHES]:
        shell = _Shell(scratch, command.replace("protege launch ", "protege check ", 1))
        got = shell.proc.wait(timeout=120)
        shell.interrupt()
        assert got == 0 and shell.shows(r"^team soccer: .* OK$"), f"{command}: exit {got}\n{shell.text()[-3000:]}"


def test_no_team_is_one_line_and_exit_1(checkout):
    """Before any launch: each tool names where it looked and why, in one line, with no traceback."""
    for command in ("protege nodes", "protege spy --count 1"):
        shell = _Shell(checkout, f"{command} --router tcp/127.0.0.1:9")
        assert shell.proc.wait(timeout=60) == 1
        shell.interrupt()
        assert "Traceback" not in shell.text(), shell.text()
        assert any("no team at tcp/127.0.0.1:9, given with --router: is it running?" in line for line in shell.err)


@pytest.mark.integration
def test_readme_watching_commands_work_on_a_launched_team(checkout):
    found = readme_commands()
    port = str(free_port())
    launch = _Shell(checkout, f"{LAUNCH} {LAUNCH_EXTRAS}")
    background: list[_Shell] = []
    try:
        assert wait_until(lambda: (checkout / "runs" / "latest" / "endpoint").is_file(), 60), launch.text()
        for command in found:
            if command in SKIP or command in RUN_BY or command in CHECKED_LAUNCHES or command in ALONE \
                    or command in RUN_ON_SMALL_TEAM or command in (ACTIVATE, LAUNCH):
                continue
            if command in BACKGROUND:
                background.append(_Shell(checkout, command.replace(README_PORT, port)))
                assert wait_for_port(LOOPBACK, int(port), 30), background[-1].text()
                continue
            if command in RECORDERS:
                progress, summary = RECORDERS[command]
                shell = _Shell(checkout, command)
                try:
                    assert wait_until(lambda: shell.shows(progress, err=True) or shell.proc.poll() is not None, 60)
                finally:
                    code = shell.interrupt()
                assert code == 0 and shell.shows(summary), f"{command}: exit {code}\n{shell.text()[-3000:]}"
                assert "Traceback" not in shell.text()
                continue
            if command in FINITE:
                def nodes_ok() -> bool:
                    shell = _Shell(checkout, command.replace(README_PORT, port))
                    code = shell.proc.wait(timeout=60)
                    shell.interrupt()
                    assert "Traceback" not in shell.text(), shell.text()
                    return code == 0 and shell.shows(FINITE[command])
                assert wait_until(nodes_ok, 60), command
                continue
            shell = _Shell(checkout, REWRITES.get(command, command))
            try:
                def shows() -> bool:
                    return shell.shows(WATCHERS[command]) or shell.shows(WATCHERS[command], err=True)
                seen = wait_until(lambda: shows() or shell.proc.poll() is not None, 90)
                assert seen and shows(), f"{command}:\n{shell.text()[-3000:]}"
                if command == "protege view":  # the page's state holds the launched team's robots, where seen
                    url = re.search(r"http://\S+/", "".join(shell.out)).group(0)
                    assert wait_until(lambda: "clumsy" in _state(url)["robots"], 60), _state(url)
            finally:
                code = shell.interrupt()
            assert "Traceback" not in "".join(shell.err) or command.startswith("python "), shell.text()[-3000:]
            if " -f runs/" in command:  # the first robot's frames on ASC channel 1
                asc = (checkout / command.split(" -f ")[1].split()[0]).read_text()
                assert re.search(r"^\s*[0-9.]+ 1 +[0-9A-Fa-f]+x? +Rx", asc, re.M), asc[:2000]
            if command.startswith("protege "):
                assert code in (0, 130), f"{command}: exit {code}\n{shell.text()[-2000:]}"
                assert any("the newest run's, from runs/latest/endpoint" in line for line in shell.err)
    finally:
        for shell in background:
            shell.interrupt()
        assert launch.interrupt(60) in (0, 130), launch.text()[-3000:]


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_make_demo_quick_ends_with_the_table_and_its_summary(checkout):
    """The README's minute-long version of the main job, as a reader runs it (the install stamps already made)."""
    done = subprocess.run(["make", "-s", "-o", ".venv/.installed", "-o", ".venv/.installed-report", "demo-quick"],
                          cwd=checkout, capture_output=True, text=True, timeout=900, env=_clean_env())
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert re.search(r"^\| imitator \| imitator \| [0-2]/2 = \d+% \(\d+%–\d+%\) \| ", done.stdout, re.M), \
        done.stdout[-3000:]
    assert re.search(r"^\| oracle \(truth\) \| baseline \| [0-2]/2 = ", done.stdout, re.M) and "## Goals" in done.stdout
    summary = re.search(r"summary: (\S+summary\.json)$", done.stdout, re.M)
    assert summary, done.stdout[-2000:]
    data = json.loads((checkout / summary.group(1)).read_text())
    assert data["status"] == "complete" and data["evaluation"]["imitator"]["episodes"] == 2

