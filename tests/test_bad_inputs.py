"""The bad-input table (tools/bad_inputs.py), generated from the parsers of cal-runtime, cal-hil, cal-proto,
cal-train and cal-eval: every case ends with a non-zero exit and one line on stderr, before anything moves."""

from __future__ import annotations

import pytest

from tools.bad_inputs import Case, cases, run, verdict


@pytest.fixture(scope="module")
def table() -> list[Case]:
    return [c for c in cases() if isinstance(c, Case)]


def test_every_generated_bad_input_is_one_line_and_a_non_zero_exit(table: list[Case]) -> None:
    assert len(table) > 300
    bad = [f"{c.command} {' '.join(c.argv)}: {why}" for c in table if (why := verdict(*run(c)))]
    assert not bad, "\n".join(bad[:20])


@pytest.mark.parametrize("command, option, value", [
    ("cal-runtime", "--speed", "nan"), ("cal-runtime", "--speed", "1e-300"), ("cal-runtime", "--seed", "-1"),
    ("cal-runtime", "--timeout", "inf"), ("cal-runtime", "--timeout", "nan"), ("cal-runtime", "--retries", "-1"),
    ("cal-hil", "--camera-port", "65536"), ("cal-hil", "--camera-port", "-1"),
    ("cal-hil", "--record", "/proc/cal-robot-out"),
    ("cal-proto", "write id", "253"), ("cal-proto", "write id", "300"), ("cal-proto", "write id", "-3"),
    ("cal-proto", "reboot --id", "253"),
    ("cal-eval", "--samples", "-1"), ("cal-eval", "--samples", "1.5"), ("cal-eval", "--digits", "10"),
    ("cal-train", "fit --seed", "-1"), ("cal-train", "fit --threads", "0"), ("cal-train", "data --k", "1"),
    ("cal-train", "sweep --workers", "0"), ("cal-train", "sweep --eval-samples", "1"),
])
def test_the_issue_s_bad_inputs_are_in_the_table(table: list[Case], command: str, option: str, value: str) -> None:
    assert any(c.command == command and c.option == option and c.value == value for c in table)


@pytest.mark.parametrize("command, argv, expect", [
    ("cal-runtime", ("--digit", "1", "--preview", "--profile", "/etc"), "is a directory"),
    ("cal-hil", ("--profile", "/etc"), "is a directory"),
    ("cal-hil", ("--faults", "corrupt=0.1,corrupt=0.2"), "given twice"),
    # a recipe key's value is checked before the run starts (trainer/recipe.py, TrainConfig)
    ("cal-train", ("fit", "--digit", "1", "--set", "particles=nan"), "particles must be int"),
    ("cal-train", ("fit", "--digit", "1", "--set", "particles=1"), "particles must be >= 2"),
    ("cal-train", ("fit", "--digit", "1", "--set", "generations=-1"), "generations must be >= 0"),
    ("cal-train", ("fit", "--digit", "1", "--set", "seed=-1"), "seed must be 0..4294967295"),
    ("cal-train", ("fit", "--digit", "1", "--set", "fitness.alpha=nan"), "finite"),
])
def test_free_text_options_checked_where_used(command: str, argv: tuple[str, ...], expect: str) -> None:
    rc, err = run(Case(command, argv, "", ""))
    assert verdict(rc, err) is None and expect in err, err
