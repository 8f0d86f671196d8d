"""The result object of one simulated insertion."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from .modes import ModeSet

__all__ = ["SimulationResult"]


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """Time histories of one simulated insertion, in SI units.

    Sign convention: positive deflection is the direction of the initial
    transverse cutting force (bevel orientation at entry); every 180-degree
    rotation flips the transverse force.  ``Fx_N`` is the axial force the
    carrier applies to the needle (positive pushing it into the tissue),
    ``Fy_N`` the lateral force and ``Mz_Nm`` the in-plane torque about the
    needle base (eqs. 12a-c).

    Attributes
    ----------
    time_s, depth_m : ndarray
        Time and tip depth below the tissue surface (= carrier position X).
    phi, dphi, ddphi : ndarray
        Generalised coordinates and their time derivatives, shape (T, n).
    tip_deflection_m, tip_slope_rad : ndarray
        w(l, t) = sum(phi) and w'(l, t).
    cutting_axial_N, cutting_transverse_N : ndarray
        F_c_xi and signed F_c_eta acting at the tip.
    friction_N : ndarray
        Total friction force on the inserted length (opposing the motion).
    Fx_N, Fy_N, Mz_Nm : ndarray
        Carrier force and torque.
    path_depth_m, path_deflection_m : ndarray
        The stored cutting path p(d).
    modes : ModeSet
        Mode shapes, for the needle shape at any x.
    info : dict
        Inputs, settings, package version and run time (JSON-serialisable).
    """

    time_s: NDArray
    depth_m: NDArray
    phi: NDArray
    dphi: NDArray
    ddphi: NDArray
    tip_deflection_m: NDArray
    tip_slope_rad: NDArray
    cutting_axial_N: NDArray
    cutting_transverse_N: NDArray
    friction_N: NDArray
    Fx_N: NDArray
    Fy_N: NDArray
    Mz_Nm: NDArray
    path_depth_m: NDArray
    path_deflection_m: NDArray
    modes: ModeSet
    info: dict[str, Any] = field(default_factory=dict)

    # ---- scalar summaries ----------------------------------------------------
    @property
    def final_tip_deflection_m(self) -> float:
        """Tip deflection at the end of the run [m]."""
        return float(self.tip_deflection_m[-1])

    def tip_deflection_at_depth(self, depth_m: ArrayLike) -> NDArray:
        """Tip deflection when the tip first reached each depth (forward insertions) [m]."""
        d = np.asarray(depth_m, float)
        x = np.maximum.accumulate(self.depth_m)
        keep = np.concatenate([[True], np.diff(x) > 0])
        return np.interp(d, x[keep], self.tip_deflection_m[keep])

    # ---- needle shape ---------------------------------------------------------
    def shape(self, x_m: ArrayLike, t_s: float | None = None) -> NDArray:
        """Needle deflection w(x, t) [m] at needle coordinates ``x_m`` (0 = base).

        ``t_s`` defaults to the end of the run; between output times the
        generalised coordinates are interpolated linearly.
        """
        t = self.time_s[-1] if t_s is None else float(t_s)
        if not (self.time_s[0] <= t <= self.time_s[-1]):
            raise ValueError(f"t_s = {t!r} s is outside the simulated interval "
                             f"[{self.time_s[0]:g}, {self.time_s[-1]:g}] s")
        x = np.asarray(x_m, float)
        if np.any((x < 0) | (x > self.modes.length_m)):
            raise ValueError(f"x_m must lie in [0, {self.modes.length_m:g}] m")
        phi_t = np.array([np.interp(t, self.time_s, self.phi[:, i]) for i in range(self.modes.n)])
        return self.modes.W(x) @ phi_t

    # ---- export ---------------------------------------------------------------
    def to_pandas(self) -> pd.DataFrame:
        """Time histories as a DataFrame with units in the column names (mm at the edge)."""
        return pd.DataFrame({
            "time_s": self.time_s,
            "depth_mm": 1e3 * self.depth_m,
            "tip_deflection_mm": 1e3 * self.tip_deflection_m,
            "tip_slope_rad": self.tip_slope_rad,
            "cutting_axial_N": self.cutting_axial_N,
            "cutting_transverse_N": self.cutting_transverse_N,
            "friction_N": self.friction_N,
            "Fx_N": self.Fx_N,
            "Fy_N": self.Fy_N,
            "Mz_Nm": self.Mz_Nm,
        })

    def plot(self, axes: Any = None) -> Any:
        """Plot tip deflection against depth and the carrier forces.

        Parameters
        ----------
        axes : sequence of two matplotlib Axes, optional
            Where to draw; a new figure with two panels is made when omitted.

        Returns
        -------
        matplotlib.figure.Figure
        """
        import matplotlib.pyplot as plt

        if axes is None:
            fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
        else:
            fig = axes[0].figure
        a0, a1 = axes
        a0.plot(1e3 * self.depth_m, 1e3 * self.tip_deflection_m, lw=1.5)
        a0.set_xlabel("insertion depth [mm]")
        a0.set_ylabel("tip deflection [mm]")
        a0.set_title(self.info.get("label", "simulated insertion"))
        a0.grid(True, alpha=0.3)
        a1.plot(self.time_s, self.Fx_N, label="Fx [N]")
        a1.plot(self.time_s, self.Fy_N, label="Fy [N]")
        a1.plot(self.time_s, 10 * self.Mz_Nm, label="10 x Mz [N m]")
        a1.set_xlabel("time [s]")
        a1.set_ylabel("carrier force / torque")
        a1.legend(loc="best")
        a1.grid(True, alpha=0.3)
        return fig
