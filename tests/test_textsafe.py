"""Strings from outside are printed with their control characters escaped and their length bounded."""

from navd.textsafe import printable


def test_an_ansi_escape_is_printed_as_its_escape():
    assert printable("\x1b[31mred\x1b[0m") == "\\x1b[31mred\\x1b[0m"


def test_newlines_tabs_del_and_c1_controls_are_escaped():
    assert printable("a\nb\tc\x7fd\x9be") == "a\\x0ab\\x09c\\x7fd\\x9be"


def test_printable_unicode_is_kept_and_a_unicode_control_escaped():
    assert printable("Zürich \u202e") == "Zürich \\u202e"


def test_a_long_value_is_cut_and_its_length_said():
    s = printable("x" * 10_000, limit=20)
    assert s == "x" * 20 + "... (10000 characters)"


def test_bytes_and_other_objects():
    assert printable(b"\xff\x1b") == "\\xff\\x1b"
    assert printable([1, 2]) == "[1, 2]"
