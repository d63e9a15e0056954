"""Option types that check a value as argparse reads it, so that a bad number is one usage
error naming the option before any work starts (no NaN or infinity reaches a simulation)."""

from __future__ import annotations

import argparse
import math


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return v


def finite(text: str) -> float:
    """Any finite number."""
    return _number(text)


def positive(text: str) -> float:
    """A finite number > 0 (durations, rates, step sizes, tolerances)."""
    v = _number(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def nonnegative(text: str) -> float:
    """A finite number >= 0 (noise levels)."""
    v = _number(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return v


def factor(text: str) -> float:
    """A finite factor >= 1 (a spread ×[1/f, f])."""
    v = _number(text)
    if not v >= 1:
        raise argparse.ArgumentTypeError(f"must be a factor >= 1, got {text!r}")
    return v


def _integer(text: str, lo: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < lo:
        raise argparse.ArgumentTypeError(f"must be at least {lo}, got {text!r}")
    return v


def count(text: str) -> int:
    """An integer >= 1."""
    return _integer(text, 1)


def nonnegative_int(text: str) -> int:
    """An integer >= 0."""
    return _integer(text, 0)


def integer(text: str) -> int:
    """Any integer (seeds)."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


MAX_SAMPLES = 10_000_000    # a sampled output of more is refused before any work


def check_samples(n: float, what: str) -> int:
    """``n`` output samples (duration × rate, duration / step): at most :data:`MAX_SAMPLES`."""
    if not n <= MAX_SAMPLES:
        raise ValueError(f"{what} gives {n:.3g} samples; at most {MAX_SAMPLES:.0e}")
    return int(n)


def joint_value(text: str, *, positive_value: bool = False) -> tuple[str, float]:
    """``JOINT=VALUE`` (``vertical=10``): the joint name and a finite value."""
    from robotau_jax.inputs import joint_index

    name, sep, value = text.partition("=")
    if not sep:
        raise ValueError(f"expected JOINT=VALUE (e.g. vertical=10), got {text!r}")
    joint_index(name.strip())
    try:
        v = (positive if positive_value else finite)(value.strip())
    except argparse.ArgumentTypeError as e:
        raise ValueError(f"{text!r}: {e}") from None
    return name.strip(), v
