"""The suite's own compile settings (tests/conftest.py): tests compile at XLA:CPU's
fastest-compiling flags, and a test marked `xla_defaults` runs where users run, at
XLA's defaults, in a child pytest."""

import os

import pytest
from conftest import FAST_COMPILE, TEST_XLA_FLAGS


def test_the_suite_compiles_with_its_fast_flags_unless_told_not_to():
    flags = os.environ.get("XLA_FLAGS", "")
    assert (TEST_XLA_FLAGS in flags) == (os.environ.get("RVGGT_TEST_XLA_DEFAULTS") != "1"), flags


@pytest.mark.xla_defaults
def test_a_test_marked_xla_defaults_runs_at_the_defaults():
    assert os.environ.get("RVGGT_TEST_XLA_DEFAULTS") == "1"  # in the child, whatever the parent ran under
    assert TEST_XLA_FLAGS not in os.environ.get("XLA_FLAGS", "") and not FAST_COMPILE
