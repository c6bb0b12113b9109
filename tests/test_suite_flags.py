"""The suite's own compile settings (tests/suite_flags.py): tests compile at XLA:CPU's
fastest-compiling flags, and a test marked `xla_defaults` runs where users run, at
XLA's defaults, in a child pytest."""

import os

import pytest
from suite_flags import FAST_COMPILE, TEST_XLA_FLAGS


def test_the_suite_compiles_with_its_fast_flags_unless_told_not_to():
    flags = os.environ.get("XLA_FLAGS", "")
    assert (TEST_XLA_FLAGS in flags) == (os.environ.get("RVGGT_TEST_XLA_DEFAULTS") != "1"), flags


@pytest.mark.xla_defaults
def test_a_test_marked_xla_defaults_runs_at_the_defaults():
    assert os.environ.get("RVGGT_TEST_XLA_DEFAULTS") == "1"  # in the child, whatever the parent ran under
    assert TEST_XLA_FLAGS not in os.environ.get("XLA_FLAGS", "") and not FAST_COMPILE


_CHILD_CONFTEST = """
import pytest
from suite_flags import pytest_pyfunc_call  # noqa: F401  (the suite's own hook)


def pytest_configure(config):
    config.addinivalue_line("markers", "xla_defaults: run at XLA's defaults")
"""

_CHILD_TESTS = """
import os
import pytest

def _record(name):
    with open(os.path.join(os.environ["PIDS"], name), "w") as f:
        f.write(f"{os.getpid()} {os.environ.get('RVGGT_TEST_XLA_DEFAULTS')}")

def test_unmarked():
    _record("unmarked")

@pytest.mark.xla_defaults
@pytest.mark.parametrize("n", [1, 2])
def test_passes(n):
    _record(f"passes{n}")

@pytest.mark.xla_defaults
def test_fails():
    assert 1 + 1 == 3, "wrong sum in the child"

@pytest.mark.xla_defaults
def test_skips():
    pytest.skip("nothing to see in the child")

@pytest.mark.xla_defaults
@pytest.mark.xfail(strict=True, reason="said to fail")
def test_strict_xfail_that_passes():
    pass
"""


def test_a_modules_xla_defaults_tests_run_in_one_child_and_report_each_outcome(tmp_path):
    """The hook itself, on a throwaway project: the marked tests of a module run in one
    child process at the defaults (a pass, a failure with the child's words, a skip with
    its reason, a strict xfail that passes judged by the parent's mark), the unmarked one
    in the parent."""
    import subprocess
    import sys
    import xml.etree.ElementTree as ElementTree
    from pathlib import Path

    project, pids = tmp_path / "project", tmp_path / "pids"
    project.mkdir()
    pids.mkdir()
    (project / "conftest.py").write_text(_CHILD_CONFTEST)
    (project / "test_marked.py").write_text(_CHILD_TESTS)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST_", "RVGGT_TEST_XLA_DEFAULTS"))}
    env.update(PYTHONPATH=str(Path(__file__).parent), PIDS=str(pids))
    report = tmp_path / "report.xml"
    command = [sys.executable, "-m", "pytest", str(project), "-p", "no:cacheprovider", "-o", "addopts=-q"]
    command += [f"--rootdir={project}", f"--junitxml={report}", f"--basetemp={tmp_path / 'base'}"]
    done = subprocess.run(command, cwd=project, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 1, done.stdout[-3000:]  # failures
    outcomes = {}
    for case in ElementTree.parse(report).getroot().iter("testcase"):
        kinds = {element.tag: element for element in case}
        outcomes[case.get("name")] = next((k for k in ("failure", "error", "skipped") if k in kinds), "passed")
        if case.get("name") == "test_fails":
            assert "wrong sum in the child" in kinds["failure"].get("message", "") + (kinds["failure"].text or "")
        if case.get("name") == "test_skips":
            assert "nothing to see in the child" in kinds["skipped"].get("message", "")
    expected = {"test_unmarked": "passed", "test_passes[1]": "passed", "test_passes[2]": "passed"}
    failed = {"test_fails": "failure", "test_strict_xfail_that_passes": "failure"}  # a strict xfail that passes fails
    assert outcomes == {**expected, **failed, "test_skips": "skipped"}
    recorded = {f.name: f.read_text().split() for f in pids.iterdir()}
    parent, defaults = recorded["unmarked"], recorded["passes1"]
    assert parent[1] == "None" and defaults[1] == "1"  # the parent at the fast flags, the child at the defaults
    assert recorded["passes2"][0] == defaults[0] != parent[0]  # both marked tests in one child, not the parent
