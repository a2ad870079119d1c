"""The compiled per-step kernels (`steps`) for a process that must not wait for them: the learner
node. Importing this module imports nothing of numba; the thread does."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from marl_ros.core.fast import unavailable_reason


class BackgroundSteps:
    """The compiled steps for a process that must not wait for them (a node): the kernels
    load (or compile, on a machine whose cache is cold) in a background thread, and until they
    are ready `steps_for(learner)` is the learner itself. As both give the same bits, when the
    switch happens changes nothing but the speed.

    `on_ready(seconds, problem)` is called from that thread once it is done: problem None when
    the compiled steps are in use from then on, else why they are not."""

    def __init__(self, enabled: bool = True,
                 on_ready: Callable[[float, str | None], None] | None = None) -> None:
        self.ready = False
        self.problem: str | None = None if enabled else "off"
        self._on_ready = on_ready
        self._for: tuple[Any, Any] | None = None  # (learner, its steps)
        if enabled:
            threading.Thread(target=self._load, name="compiled-steps", daemon=True).start()

    def _load(self) -> None:
        started = time.perf_counter()
        problem = unavailable_reason()
        if problem is None:
            try:
                from marl_ros.core.fast.steps import warm_up

                warm_up()
            except Exception as err:  # noqa: BLE001 - the Python path stays; say why
                problem = f"the kernels did not compile ({type(err).__name__}: {err})"
        self.problem = problem
        self.ready = problem is None
        if self._on_ready is not None:
            self._on_ready(time.perf_counter() - started, problem)

    def steps_for(self, learner: Any) -> Any:
        """What acts and learns for `learner` (see `Agent.steps`): its compiled steps once
        ready and when it qualifies (`steps_problem`), else the learner."""
        if not self.ready:
            return learner
        held = self._for
        if held is None or held[0] is not learner:
            from marl_ros.core.fast.steps import compiled_steps, steps_problem

            held = self._for = (learner, compiled_steps(learner)
                                if steps_problem(learner) is None else None)
        return learner if held[1] is None else held[1]
