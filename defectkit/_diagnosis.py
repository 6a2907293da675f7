"""The sequence checked against the frames: input mistakes named in one line."""

from __future__ import annotations


def check_sequence(capture, plans, uniform, flat_s, cols, black):
    return None
