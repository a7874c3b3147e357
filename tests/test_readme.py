"""The README's output blocks are what their commands print (`tests/readme_blocks.py`)."""

import pytest

import readme_blocks


@pytest.mark.slow  # runs every command the README shows: a quarter of the whole suite
def test_readme_blocks_are_what_the_commands_print():
    problems = readme_blocks.check()
    assert not problems, "\n".join(problems)


def test_the_check_sees_a_stale_block():
    text = "intro\n\n```\n$ echo hello\nhallo\n```\n\n```\n$ echo took 3.2 s\ntook 9.9 s\n```\n"
    problems = readme_blocks.check(text)
    assert len(problems) == 1 and "'hallo'" in problems[0] and "'hello'" in problems[0]  # timings are masked
