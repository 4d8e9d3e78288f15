"""Every state transition of the runtime, in one place (as openpilot's selfdrived/state.py keeps them).

The loop reports what happened as an Event; next_state() says where that leads from where it is.
docs/architecture.md has the table as prose.
"""

from __future__ import annotations

from enum import StrEnum

from tiwm.io.plan import State


class Event(StrEnum):
    WARMED_UP = "warmed_up"  # the engine's warm-up inferences are done
    HISTORY_SHORT = "history_short"  # the ring does not yet span the history (after start, a reset)
    HISTORY_GAP = "history_gap"  # a frame of the strided history is missing
    PLANNED = "planned"  # a plan over a complete history, sent as OK or LATE
    PLANNED_DEGRADED = "planned_degraded"  # a plan flagged DEGRADED or INVALID
    FAULT = "fault"  # inference failed or gave a non-finite trajectory
    SILENT = "silent"  # no accepted scene for the watchdog's periods
    RESUMED = "resumed"  # a scene accepted again after SILENT
    STOPPED = "stopped"  # SIGINT/SIGTERM


# event -> the state it leads to; GUARDS: the states it leads from (all when absent)
TRANSITIONS: dict[Event, State] = {
    Event.WARMED_UP: State.WARMING,
    Event.HISTORY_SHORT: State.WARMING,
    Event.HISTORY_GAP: State.DEGRADED,
    Event.PLANNED: State.ACTIVE,
    Event.PLANNED_DEGRADED: State.DEGRADED,
    Event.FAULT: State.FAULT,
    Event.SILENT: State.STALE,
    Event.RESUMED: State.WARMING,
    Event.STOPPED: State.STOPPED,
}
GUARDS: dict[Event, frozenset[State]] = {Event.RESUMED: frozenset({State.STALE})}
# entering one of these stops control targets from the last plan, and voids the plan check's reference
SERVES_NO_PLAN = frozenset({State.STALE, State.FAULT, State.WARMING})


def next_state(state: State, event: Event) -> State:
    """Where `event` leads from `state` (itself where the event does not apply)."""
    if event in GUARDS and state not in GUARDS[event]:
        return state
    return TRANSITIONS[event]
