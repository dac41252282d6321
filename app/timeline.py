"""Timeline playback: advances the app's time at a chosen speed in a daemon thread.

The player knows nothing about viser: it reads the current time and duration through two
callables and moves time with a third. Times are seconds from the first IMU sample.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

#: Speed choices shown in the "Speed" dropdown (label -> factor).
SPEEDS: dict[str, float] = {
    "0.25x": 0.25, "0.5x": 0.5, "1x": 1.0, "2x": 2.0, "4x": 4.0, "8x": 8.0,
}

#: Playback tick, seconds (GUI updates are throttled separately).
TICK = 0.05


class Player:
    """Play / pause / loop over ``[0, duration()]``.

    Args:
        get_time: current time (seconds from start).
        get_duration: timeline length in seconds.
        set_time: moves every view to a time.
        on_state: called when playing starts or stops (to relabel the Play button).
    """

    def __init__(
        self,
        get_time: Callable[[], float],
        get_duration: Callable[[], float],
        set_time: Callable[[float], None],
        on_state: Callable[[bool], None] | None = None,
    ) -> None:
        self._get_time = get_time
        self._get_duration = get_duration
        self._set_time = set_time
        self._on_state = on_state
        self.speed = 1.0
        self.loop = True
        self._playing = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="player", daemon=True)
        self._thread.start()

    @property
    def playing(self) -> bool:
        return self._playing.is_set()

    def play(self) -> None:
        if self._get_time() >= self._get_duration() - 1e-9:
            self._set_time(0.0)  # pressing Play at the end starts over
        self._playing.set()
        if self._on_state:
            self._on_state(True)

    def pause(self) -> None:
        self._playing.clear()
        if self._on_state:
            self._on_state(False)

    def toggle(self) -> None:
        self.pause() if self.playing else self.play()

    def set_speed(self, speed: float) -> None:
        if not 0.0 < speed <= 64.0:
            raise ValueError(f"speed must be in (0, 64], got {speed}")
        self.speed = float(speed)

    def close(self) -> None:
        self._closed = True
        self._playing.set()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def _run(self) -> None:
        last = time.monotonic()
        while not self._closed:
            if not self._playing.wait(0.5):
                last = time.monotonic()
                continue
            if self._closed:
                return
            time.sleep(TICK)
            now = time.monotonic()
            dt, last = now - last, now
            if not self._playing.is_set():
                continue
            t = self._get_time() + min(dt, 0.5) * self.speed
            duration = self._get_duration()
            if t > duration:
                if self.loop:
                    t = 0.0
                else:
                    self._set_time(duration)
                    self.pause()
                    continue
            self._set_time(t)
