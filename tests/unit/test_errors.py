"""Error messages that name parameters: Python spells them as parameters, a front end as its
own flags (ncsverify.errors.Param)."""

from __future__ import annotations

import pickle

from ncsverify.cli import PARAMETER_FLAGS
from ncsverify.errors import ConfigError, EnvironmentProblem, Param

FLAGS = {"n_jobs": "--jobs", "resume": "--resume", "out_dir": "--out"}


def test_a_parameter_is_spelled_with_or_without_its_value():
    assert Param("n_jobs").spelled({}) == "n_jobs"
    assert Param("n_jobs", 0).spelled({}) == "n_jobs=0"
    assert Param("out_dir", "/tmp/x").spelled({}) == "out_dir='/tmp/x'"
    assert Param("n_jobs").spelled(FLAGS) == "--jobs"
    assert Param("n_jobs", 0).spelled(FLAGS) == "--jobs 0"
    assert Param("out_dir", "/tmp/x").spelled(FLAGS) == "--out /tmp/x"
    assert Param("resume", True).spelled(FLAGS) == "--resume"  # a switch: the flag alone
    assert Param("resume", True).spelled({}) == "resume=True"
    assert Param("other", 1).spelled(FLAGS) == "other=1"  # no flag: the parameter


def test_an_error_reads_as_python_and_spells_itself_for_the_cli():
    error = ConfigError(Param("n_jobs", 0), " is not a worker count; use ", Param("resume", True))
    assert str(error) == "n_jobs=0 is not a worker count; use resume=True"
    assert error.spelled(FLAGS) == "--jobs 0 is not a worker count; use --resume"
    # A plain message is unchanged either way.
    assert str(ConfigError("plain")) == ConfigError("plain").spelled(FLAGS) == "plain"
    assert str(EnvironmentProblem()) == ""


def test_errors_survive_pickling_between_processes():
    """A worker's exception is pickled to the campaign's process."""
    error = EnvironmentProblem(Param("scheduler", "tcp://h:1"), ": no scheduler")
    again = pickle.loads(pickle.dumps(error))
    assert type(again) is EnvironmentProblem and str(again) == str(error)
    assert again.spelled(PARAMETER_FLAGS) == "--scheduler tcp://h:1: no scheduler"


def test_every_flag_of_the_table_is_a_flag_of_the_cli():
    from ncsverify.cli import build_parser

    parser = build_parser()
    subparsers = next(a for a in parser._actions if a.dest == "command").choices
    flags = {o for sub in subparsers.values() for a in sub._actions for o in a.option_strings}
    assert set(PARAMETER_FLAGS.values()) <= flags
