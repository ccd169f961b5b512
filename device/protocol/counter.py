"""Alive-counter tracking per frame id (E2E): each received counter is ok, repeated or jumped(n)."""

from __future__ import annotations

from dataclasses import dataclass, field

COUNTER_MODULO = 16


@dataclass(frozen=True)
class CounterVerdict:
    """Classification of one received counter. ``lost`` = frames missed before it (jumped only)."""

    kind: str  # "ok" | "repeated" | "jumped"
    lost: int = 0

    @property
    def ok(self) -> bool:
        return self.kind == "ok"


OK = CounterVerdict("ok")
REPEATED = CounterVerdict("repeated")
JUMPED = tuple(CounterVerdict("jumped", n) for n in range(COUNTER_MODULO))  # index = frames lost


@dataclass
class CounterStats:
    """Totals for one frame id."""

    ok: int = 0
    repeated: int = 0
    jumped: int = 0
    lost: int = 0


@dataclass
class CounterChecker:
    """Per-id alive-counter state. The first counter seen for an id (or after `reset`) is ok.

    ``check(frame_id, counter)``: ``counter == last + 1 (mod 16)`` -> OK; ``== last`` -> REPEATED
    (last is kept); otherwise JUMPED[n] with ``n = (counter - last - 1) mod 16`` frames lost.
    A gap of 16 or more frames is invisible to a 4-bit counter; the stale-sensor timeout covers it.
    """

    last: dict[int, int] = field(default_factory=dict)
    stats: dict[int, CounterStats] = field(default_factory=dict)

    def check(self, frame_id: int, counter: int) -> CounterVerdict:
        prev = self.last.get(frame_id)
        st = self.stats.get(frame_id)
        if st is None:
            st = self.stats[frame_id] = CounterStats()
        if prev is None or counter == (prev + 1) % COUNTER_MODULO:
            self.last[frame_id] = counter
            st.ok += 1
            return OK
        if counter == prev:
            st.repeated += 1
            return REPEATED
        self.last[frame_id] = counter
        n = (counter - prev - 1) % COUNTER_MODULO
        st.jumped += 1
        st.lost += n
        return JUMPED[n]

    def reset(self, frame_id: int | None = None) -> None:
        """Forget the last counter of one id (or of all): the next one is accepted as ok."""
        if frame_id is None:
            self.last.clear()
        else:
            self.last.pop(frame_id, None)
