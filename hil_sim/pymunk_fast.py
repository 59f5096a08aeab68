"""Cheap reads and writes of pymunk bodies for the arm's 1 kHz loop (hil_sim/arm.py).

The Python servo controller, not pymunk's solver, dominates a physics step, and most of the
controller's cost is getting at the bodies: a cffi call (cpBodyGetAngle ...) costs ~0.5 us here,
an index into the body's memory ~0.1 us. `FastAccess.view(body, space)` is the body's chipmunk
struct seen as doubles (`v[A]` angle, `v[W]` angular velocity, `v[T] = torque`) when a probe body
reads and writes back exactly through it and body sleeping is off (cpBodySetTorque also wakes the
body, which only matters when bodies can sleep); otherwise the public properties, same indices.
"""

from __future__ import annotations

import pymunk

# Slots of a body's angle, angular velocity and torque in chipmunk's cpBody struct, counted in doubles
# (after the two integration function pointers: m, m_inv, i, i_inv, cog, p, v, f, then a, w, t).
A, W, T = 14, 15, 16


class BodyView:
    """The fallback view: the same three slots through pymunk's public properties."""

    __slots__ = ("_b",)

    def __init__(self, body: pymunk.Body) -> None:
        self._b = body

    def __getitem__(self, k: int) -> float:
        return self._b.angle if k == A else self._b.angular_velocity if k == W else self._b.torque

    def __setitem__(self, k: int, v: float) -> None:
        if k != T:
            raise IndexError("only the torque slot is written")
        self._b.torque = v


class FastAccess:
    """Body views and a space stepper, direct into chipmunk's memory when its layout is the expected one."""

    def __init__(self) -> None:
        try:
            from pymunk._chipmunk_cffi import ffi, lib

            self.space_stepper = lambda sp: (lib.cpSpaceStep, sp._space)  # without pymunk's callback bookkeeping
            self._ffi, self._lib = ffi, lib
            self.direct = self._probe()
        except (ImportError, AttributeError):  # pragma: no cover - only on a different pymunk layout
            self.space_stepper = lambda sp: (lambda _h, dt: sp.step(dt), None)
            self.direct = False

    def _probe(self) -> bool:
        ffi, lib = self._ffi, self._lib
        b = pymunk.Body(1.25, 2.5)
        b.angle, b.angular_velocity, b.torque = 0.123456789, -4.5678912, 7.891234
        d = ffi.cast("double *", b._body)
        if (d[A], d[W], d[T]) != (0.123456789, -4.5678912, 7.891234):
            return False
        d[T] = -3.25
        return lib.cpBodyGetTorque(b._body) == -3.25 and lib.cpBodyGetAngle(b._body) == 0.123456789

    def view(self, body: pymunk.Body, space: pymunk.Space):
        """Indexable [A], [W], [T] of `body` (T writable)."""
        if self.direct and space.sleep_time_threshold == float("inf"):
            return self._ffi.cast("double *", body._body)
        return BodyView(body)
