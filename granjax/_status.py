"""The one status vocabulary of granjax: of a fit, a scene result, a profile of a batch and the
command line (exit 0 for ``converged``/``at_bound``/``simulated``, 1 for the others).

A ``str`` enum: ``Status.CONVERGED == "converged"``, and it is written to result.json and the
CSV tables as its plain value. The fit engine's solver codes (:data:`STATUS_CONVERGED`
...) say why a solver stopped; :func:`of_fit` turns them into a Status.
"""

from __future__ import annotations

import enum

__all__ = ["Status", "of_fit", "SOLVER_MESSAGES", "STDERR_REASONS", "reason_text", "steps_text"]

# The fit engine's solver codes and what they mean.
STATUS_CONVERGED, STATUS_MAX_STEPS, STATUS_NONFINITE, STATUS_FAILED = 0, 1, 2, 3
SOLVER_MESSAGES = {
    STATUS_CONVERGED: "converged",
    STATUS_MAX_STEPS: "maximum number of steps reached before the tolerances were met",
    STATUS_NONFINITE: "non-finite residuals or parameters",
    STATUS_FAILED: "the solver failed (singular or divergent steps)",
}



def steps_text(n_steps, max_steps_reached: bool) -> str:
    """The solver's step count in words. Levenberg-Marquardt retries a first run that stopped
    short of its tolerances once, from the start, each run at most ``max_steps`` steps, and its
    count is of both runs: a fit stopped at ``max_steps`` took both (``max_steps = 2``: 4 steps)."""
    if max_steps_reached:
        return (f"{int(n_steps)} steps over 2 runs: the first and a retry from the start, each at most "
                "max_steps")
    return f"{int(n_steps)} steps"


# Bit flags: why an error bar is missing or unreliable.
AT_BOUND, SINGULAR, ILL_CONDITIONED, NOT_CONVERGED, NO_DOF, FIXED = 1, 2, 4, 8, 16, 32
STDERR_REASONS = {
    AT_BOUND: "at bound",
    SINGULAR: "singular J^T J",
    ILL_CONDITIONED: "ill-conditioned J^T J",
    NOT_CONVERGED: "not converged",
    NO_DOF: "no degrees of freedom",
    FIXED: "fixed",
}


def reason_text(code: int) -> str:
    """The reasons of an error-bar code in words ("" for none)."""
    return "; ".join(text for bit, text in STDERR_REASONS.items() if int(code) & bit)


class Status(str, enum.Enum):
    """``converged``; ``at_bound`` (converged with a parameter held at a bound); ``not_converged``
    (the solver stopped before its tolerances); ``no_solution`` (the model has no solution at the
    best parameters found); ``simulated`` (model curves, no fit)."""

    CONVERGED = "converged"
    AT_BOUND = "at_bound"
    NOT_CONVERGED = "not_converged"
    NO_SOLUTION = "no_solution"
    SIMULATED = "simulated"

    def __str__(self) -> str:
        return self.value

    @property
    def rank(self) -> int:
        """Worse is larger: a batch's status is its worst member's."""
        return _RANK[self]

    @property
    def ok(self) -> bool:
        """A result to use (exit 0)."""
        return self in (Status.CONVERGED, Status.AT_BOUND, Status.SIMULATED)


_RANK = {Status.CONVERGED: 0, Status.SIMULATED: 0, Status.AT_BOUND: 1, Status.NOT_CONVERGED: 2,
         Status.NO_SOLUTION: 3}


def of_fit(converged: bool, at_bound: bool, exists: bool = True) -> Status:
    """The Status of one fit from the engine's verdicts."""
    if not exists:
        return Status.NO_SOLUTION
    if not converged:
        return Status.NOT_CONVERGED
    return Status.AT_BOUND if at_bound else Status.CONVERGED
