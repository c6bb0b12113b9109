"""The suite's XLA flags, and the child pytest that runs `xla_defaults` tests where users run.

XLA:CPU's fastest-compiling code generation for the suite (conftest applies it before JAX
starts its backend; the processes tests start inherit it): the legacy elemental emitters
at LLVM -O0 compile the suite's programs about 3x faster (the "small" preset's clip-form
gradient: 20.8 s against 6.0 s on 2 Zen 3 cores), and compiling is most of a cold run's
time. The numerics are the same program's to float rounding; parity holds within the
fixtures' tolerances, and bit-exactness between runs is between programs compiled alike.
RVGGT_TEST_XLA_DEFAULTS=1 runs the suite at XLA's defaults, as users run the tool.

A test marked `xla_defaults` claims bits that hold between two different programs at
XLA's default code generation (where users run). Under the fast flags it runs in a child
pytest at those defaults (`pytest_pyfunc_call`), with the other marked tests of its module
in the same child, so the programs they share compile once. Nothing here imports JAX.
"""

import os
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import pytest

TEST_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
# The caller's XLA_FLAGS less these flags, whatever their values (xdist's workers inherit
# the controller's environment, which has them appended already): what the
# `xla_defaults` children run under.
_TEST_FLAG_NAMES = {flag.split("=")[0] for flag in TEST_XLA_FLAGS.split()}
INHERITED_XLA_FLAGS = " ".join(
    flag for flag in os.environ.get("XLA_FLAGS", "").split() if flag.split("=")[0] not in _TEST_FLAG_NAMES
)
FAST_COMPILE = os.environ.get("RVGGT_TEST_XLA_DEFAULTS") != "1"

# Seconds the child pytest of one module's `xla_defaults` tests may take (a hung child
# fails its tests instead of holding the run).
CHILD_TIMEOUT_S = 1200


def apply_test_flags() -> None:
    """Appends the suite's flags to XLA_FLAGS (before JAX starts), unless told not to."""
    if FAST_COMPILE:
        os.environ["XLA_FLAGS"] = f"{INHERITED_XLA_FLAGS} {TEST_XLA_FLAGS}".strip()


def host_devices_env(count: int) -> dict[str, str]:
    """This process's environment for a child that sees `count` CPU devices (the suite's
    XLA flags kept)."""
    flag = "--xla_force_host_platform_device_count"
    kept = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(flag)]
    flags = " ".join([*kept, f"{flag}={count}"])
    return {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}


# nodeid -> ("passed" | "failed" | "skipped", the child's words), per test already run.
_OUTCOMES: dict[str, tuple[str, str]] = {}


def _junit_key(item: pytest.Item) -> tuple[str, str]:
    """(classname, name) as the JUnit report names `item`."""
    module = ".".join(Path(item.path).relative_to(item.config.rootpath).with_suffix("").parts)
    classes = [node.name for node in item.listchain() if isinstance(node, pytest.Class)]
    return ".".join([module, *classes]), item.name


def _child_env() -> dict[str, str]:
    """The environment at XLA's defaults, with none of this run's pytest settings: a
    `--basetemp` in PYTEST_ADDOPTS made a child wipe other workers' live folders."""
    env = {k: v for k, v in os.environ.items() if k != "PYTEST_ADDOPTS" and not k.startswith("PYTEST_XDIST")}
    env.pop("PYTEST_CURRENT_TEST", None)
    env.update(RVGGT_TEST_XLA_DEFAULTS="1", XLA_FLAGS=INHERITED_XLA_FLAGS)
    return env


def _run_at_defaults(items: list[pytest.Item]) -> None:
    """Runs `items` (one module's) in one child pytest at XLA's defaults and records each
    one's outcome; an item the child's report does not name fails with its output."""
    config = items[0].config
    rootpath = config.rootpath
    with tempfile.TemporaryDirectory(prefix="xla-defaults-") as folder:
        report_file = Path(folder) / "report.xml"
        command = [sys.executable, "-m", "pytest", *(item.nodeid for item in items)]
        # The parent's rootdir and ini file, so the report names tests as the parent does;
        # xfail marks are run as plain tests here and judged by the parent's own marks.
        command += [f"--rootdir={rootpath}", *(["-c", str(config.inipath)] if config.inipath else [])]
        command += ["-p", "no:cacheprovider", "-o", "addopts=-q", f"--basetemp={folder}/tmp", "--runxfail"]
        command += [f"--junitxml={report_file}", "-o", "junit_logging=all"]
        try:
            child = subprocess.run(
                command, cwd=rootpath, env=_child_env(), capture_output=True, text=True, timeout=CHILD_TIMEOUT_S
            )
            output = f"{child.stdout[-6000:]}{child.stderr[-2000:]}"
        except subprocess.TimeoutExpired:
            output = f"the child pytest ran past {CHILD_TIMEOUT_S} s"
        cases = ElementTree.parse(report_file).getroot().iter("testcase") if report_file.is_file() else []
        reported: dict[tuple[str, str], list] = {}  # a teardown error adds a second entry
        for case in cases:
            reported.setdefault((case.get("classname"), case.get("name")), []).append(case)
    for item in items:
        entries = reported.get(_junit_key(item))
        if entries is None:
            _OUTCOMES[item.nodeid] = ("failed", f"not in the child's report:\n{output}")
            continue
        elements = [element for case in entries for element in case]
        bad = [e for e in elements if e.tag in ("failure", "error")]
        skipped = [e for e in elements if e.tag == "skipped"]
        if bad:
            words = "\n".join(f"{e.get('message', '')}\n{e.text or ''}" for e in bad)
            printed = "".join(e.text or "" for e in elements if e.tag == "system-out")[-3000:]
            _OUTCOMES[item.nodeid] = ("failed", f"{words}\n{printed}")
        elif skipped:
            _OUTCOMES[item.nodeid] = ("skipped", skipped[0].get("message", ""))
        else:
            _OUTCOMES[item.nodeid] = ("passed", "")


@pytest.hookimpl(tryfirst=True)
def pytest_pyfunc_call(pyfuncitem):
    """A test marked `xla_defaults`, under the suite's fast flags, takes its outcome from a
    child pytest at XLA's defaults: it fails with the child's report and skips where the
    child skipped (its xfail marks judge the child's result here). The first such test of a
    module runs all of the module's in one child. (Its fixtures were made in this process
    too, and go unused.)"""
    if not FAST_COMPILE or pyfuncitem.get_closest_marker("xla_defaults") is None:
        return None
    if pyfuncitem.nodeid not in _OUTCOMES:
        batch = [pyfuncitem]
        # A module's tests all run in this process only without xdist or under its
        # `--dist loadfile` (the suite's default); other modes split a module, and a
        # batch there would run in every worker that has one of its tests.
        if pyfuncitem.config.getoption("dist", "no") in ("no", "loadfile"):
            batch = [
                item
                for item in pyfuncitem.session.items
                if item.path == pyfuncitem.path
                and item.get_closest_marker("xla_defaults")
                and item.nodeid not in _OUTCOMES
            ]
        _run_at_defaults(batch if pyfuncitem in batch else [pyfuncitem])
    outcome, words = _OUTCOMES.pop(pyfuncitem.nodeid)
    if outcome == "failed":
        pytest.fail(f"at XLA's default flags (a child pytest): {words}", pytrace=False)
    if outcome == "skipped":
        pytest.skip(f"skipped at XLA's default flags (a child pytest): {words}")
    return True
