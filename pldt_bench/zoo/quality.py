"""The zoo's quality levels and the normalised scores that define them.

D4RL (Fu et al. 2020, sec. 5): "medium" = the policy of a run stopped at about a third of expert
performance; "expert" = the fully trained policy. Names are only given when the measured score
meets the level (:func:`quality_of`). No heavy imports: the command line reads these too.
"""

from __future__ import annotations

# D4RL "medium": about one third of expert (Fu et al. 2020). We take the first evaluation at or
# above a normalised score of 100/3 and accept a shipped "medium" policy in [MEDIUM_MIN, MEDIUM_MAX]
# (D4RL's own medium datasets average 40-62 normalised: d4rl infos, halfcheetah/hopper/walker2d).
MEDIUM_SCORE = 100.0 / 3.0
MEDIUM_MIN, MEDIUM_MAX = 25.0, 65.0
# "expert": D4RL's expert defines 100; we call a policy expert when it reaches 90 (within 10%).
EXPERT_MIN = 90.0


def quality_of(score: float | None) -> str | None:
    """'expert' / 'medium' when a normalised score meets that level's definition, else None."""
    if score is None:
        return None
    if score >= EXPERT_MIN:
        return "expert"
    if MEDIUM_MIN <= score <= MEDIUM_MAX:
        return "medium"
    return None


__all__ = ["EXPERT_MIN", "MEDIUM_MAX", "MEDIUM_MIN", "MEDIUM_SCORE", "quality_of"]
