"""Which environment seeds are used for what: demonstrations, validation and test episodes.

Environment seeds pick a scene (``env.reset(seed=seed)``: the block's pose, the OOD transform, ...).
Keeping the purposes in disjoint ranges means no reported score comes from a scene a policy was
trained on or tuned on:

* :data:`DEMO_SEEDS` ``0 ... 99999``: scripted demonstrations (``equibot demos --seed``, default 0,
  keeps trying seeds upward until it has enough successful episodes);
* :data:`TEST_SEEDS` ``100000 ... 199999``: reported results. ``equibot eval`` plays
  ``TEST_SEEDS.start, TEST_SEEDS.start + 1, ...`` by default; every committed experiment used
  100000-100049;
* :data:`VALIDATION_SEEDS` ``200000 ... 299999``: choosing settings, checkpoints or training
  lengths without looking at the test scenes (``equibot eval --seed-start validation``).
"""

from __future__ import annotations

__all__ = ["DEMO_SEEDS", "TEST_SEEDS", "VALIDATION_SEEDS", "SEED_RANGES", "episode_seeds", "parse_seed_start"]

DEMO_SEEDS = range(0, 100_000)
TEST_SEEDS = range(100_000, 200_000)
VALIDATION_SEEDS = range(200_000, 300_000)
#: The named ranges, as ``--seed-start`` accepts them.
SEED_RANGES = {"test": TEST_SEEDS, "validation": VALIDATION_SEEDS}


def parse_seed_start(text: str | int) -> int:
    """``"test"`` / ``"validation"`` -> the first seed of that range; a number -> itself.

    Raises:
        ValueError: neither a range name nor a non-negative integer.
    """
    if isinstance(text, int):
        value = text
    elif str(text).strip().lower() in SEED_RANGES:
        return SEED_RANGES[str(text).strip().lower()].start
    else:
        try:
            value = int(str(text).strip())
        except ValueError:
            raise ValueError(f"seed start {text!r} is neither a number nor one of {sorted(SEED_RANGES)}; give e.g. "
                             f"{TEST_SEEDS.start} (the test range) or 'validation'") from None
    if value < 0:
        raise ValueError(f"seed start {value} is negative; environment seeds are >= 0 (test range from {TEST_SEEDS.start})")
    return value


def episode_seeds(start: int, episodes: int) -> list[int]:
    """The seeds ``start, start + 1, ..., start + episodes - 1``, refused if they run from one of the
    ranges above into another (a test evaluation that would play validation or demonstration scenes).

    Raises:
        ValueError: ``episodes < 1``, or the list crosses a range boundary.
    """
    start, episodes = int(start), int(episodes)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    last = start + episodes - 1
    for name, rng in {"demonstration": DEMO_SEEDS, **SEED_RANGES}.items():
        if (start in rng) != (last in rng):
            raise ValueError(
                f"episode seeds {start}..{last} run across the edge of the {name} seed range "
                f"({rng.start}..{rng.stop - 1}); start further from it or play fewer episodes"
            )
    return list(range(start, start + episodes))
