"""Pacing of the HIL: deterministic lockstep, or wall-clock real time.

Lockstep: simulated time only. Events are MCU samples (every 1/mcu_rate_hz) and controller periods
(every 1/control_rate_hz); at equal times the MCU goes first, so each control period sees the samples
published "just before" it, and the command it sends is read by the MCU at its next sample. The
controller is driven by calling `step(now_ns)` with the injected `SimClock`, so the device's log
times are simulated and two runs with the same seed give identical logs.

Real time: an MCU thread ticks on absolute wall-clock deadlines (time.perf_counter_ns), the
controller free-runs its own paced loop in another thread or process.

In both, the physics step is independent of the CAN rate: before each MCU sample at time t the plant
is advanced by however many whole steps of `plant.dt` fit up to t (several per sample when the
physics is finer than the MCU period, one every few samples when it is coarser: the MCU then samples
the latest physics state, a zero-order hold).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from hil_sim.mcu import McuEmulator
from hil_sim.plant import Plant, SensorTruth

TickHook = Callable[[float, SensorTruth], None]


class PacingError(ValueError):
    """Rates and physics step do not fit together; the message says which to change."""


class PhysicsClock:
    """Keeps the plant at the last physics step at or before the sample time `t` (s)."""

    def __init__(self, plant: Plant):
        if not plant.dt > 0:
            raise PacingError(f"plant.dt must be > 0 s, got {plant.dt!r}")
        self.plant = plant
        self.steps = 0

    def advance_to(self, t: float) -> int:
        """Step the plant up to sim time t; returns the number of physics steps taken."""
        target = int(t / self.plant.dt + 1e-6)
        n = target - self.steps
        if n > 0:
            self.plant.step(n)
            self.steps = target
        return max(0, n)


class SimClock:
    """Injected monotonic clock for lockstep: integer ns, advanced only by the pacing loop."""

    def __init__(self, start_ns: int = 1_000_000_000):
        self.start_ns = start_ns
        self.now_ns = start_ns

    def __call__(self) -> int:
        return self.now_ns

    def set_sim_time(self, t_s: float) -> None:
        self.now_ns = self.start_ns + int(round(t_s * 1e9))


@dataclass
class LockstepResult:
    mcu_ticks: int = 0
    control_steps: int = 0
    sim_time_s: float = 0.0
    wall_s: float = 0.0


class Lockstep:
    """Deterministic co-simulation of plant + MCU + controller `step(now_ns)` in one thread."""

    def __init__(self, plant: Plant, mcu: McuEmulator, controller_step: Callable[[int], object],
                 clock: SimClock, mcu_rate_hz: float, control_rate_hz: float, on_tick: TickHook | None = None):
        if control_rate_hz <= 0 or control_rate_hz > mcu_rate_hz:
            raise PacingError(f"control rate {control_rate_hz:g} Hz must be in (0, mcu rate {mcu_rate_hz:g} Hz]")
        self.plant, self.mcu, self.step_fn, self.clock = plant, mcu, controller_step, clock
        self.physics = PhysicsClock(plant)
        self.mcu_period_ns = int(round(1e9 / mcu_rate_hz))
        self.control_period_ns = int(round(1e9 / control_rate_hz))
        self.on_tick = on_tick
        self.t_mcu_ns = 0          # next MCU sample, sim ns since start
        self.t_ctl_ns = 0          # next controller period
        self.result = LockstepResult()

    def advance(self, until_s: float, progress: Callable[[float], None] | None = None) -> LockstepResult:
        """Run all events up to and including sim time `until_s`; ends with a controller period."""
        end_ns = int(round(until_s * 1e9))
        t_wall = time.perf_counter()
        r = self.result
        mcu, plant = self.mcu, self.plant
        while self.t_ctl_ns <= end_ns:
            if self.t_mcu_ns <= self.t_ctl_ns:
                t = self.t_mcu_ns * 1e-9
                self.physics.advance_to(t)
                truth = plant.truth()
                mcu.tick(t, truth)
                if self.on_tick is not None:
                    self.on_tick(t, truth)
                self.t_mcu_ns += self.mcu_period_ns
                r.mcu_ticks += 1
            else:
                self.clock.set_sim_time(self.t_ctl_ns * 1e-9)
                self.step_fn(self.clock())
                self.t_ctl_ns += self.control_period_ns
                r.control_steps += 1
                if progress is not None and r.control_steps % 50 == 0:
                    progress(self.t_ctl_ns * 1e-9)
        r.sim_time_s = (self.t_ctl_ns - self.control_period_ns) * 1e-9
        r.wall_s += time.perf_counter() - t_wall
        return r


@dataclass
class RealtimeStats:
    """MCU-side timing of a real-time run; lateness in us (wake time after the deadline)."""

    ticks: int = 0
    missed: int = 0                 # ticks that started more than one period late
    wall_s: float = 0.0
    lateness_us: list[float] = field(default_factory=list)
    compute_us: list[float] = field(default_factory=list)

    @property
    def achieved_rate_hz(self) -> float:
        return self.ticks / self.wall_s if self.wall_s > 0 else 0.0


class RealtimeMcu:
    """The MCU + plant ticking on absolute wall-clock deadlines in a background thread."""

    def __init__(self, plant: Plant, mcu: McuEmulator, mcu_rate_hz: float, on_tick: TickHook | None = None,
                 lock: threading.Lock | None = None):
        self.plant, self.mcu = plant, mcu
        self.physics = PhysicsClock(plant)
        self.period_ns = int(round(1e9 / mcu_rate_hz))
        self.on_tick = on_tick
        self.stats = RealtimeStats()
        self.lock = lock or threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def start(self, duration_s: float | None = None) -> RealtimeMcu:
        self._thread = threading.Thread(target=self._run, args=(duration_s,), name="hil-mcu", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    def _run(self, duration_s: float | None) -> None:
        st = self.stats
        period = self.period_ns
        clock = time.perf_counter_ns
        start = clock()
        k = 0
        end = None if duration_s is None else start + int(duration_s * 1e9)
        try:
            while not self._stop.is_set():
                deadline = start + k * period
                if end is not None and deadline >= end:
                    break
                now = clock()
                if deadline > now:
                    time.sleep((deadline - now) * 1e-9)
                    now = clock()
                late = now - deadline
                if late > period:
                    st.missed += 1
                with self.lock:
                    t = k * period * 1e-9
                    self.physics.advance_to(t)
                    truth = self.plant.truth()
                    self.mcu.tick(t, truth)
                    if self.on_tick is not None:
                        self.on_tick(t, truth)
                done = clock()
                st.lateness_us.append(late * 1e-3)
                st.compute_us.append((done - now) * 1e-3)
                st.ticks += 1
                k += 1
        except BaseException as exc:   # noqa: BLE001 - reported by the caller; MCU vents below
            self.error = exc
        finally:
            st.wall_s = (clock() - start) * 1e-9
            self.plant.vent()
