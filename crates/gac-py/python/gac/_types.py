"""The dicts ``gac.run`` hands over, as TypedDicts (one definition for the runtime and the stubs)."""

from typing import Literal, TypedDict


class EvalReport(TypedDict):
    """What ``run``'s callback gets after each evaluation."""

    step: int
    eval_return: float
    returns: list[float]
    lengths: list[int]


class RunReport(TypedDict):
    """What ``run`` returns."""

    outcome: Literal["finished", "interrupted"]
    step: int
    out: str
    eval_return: float | None
    evaluations: list[tuple[int, float]]
