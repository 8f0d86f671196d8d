"""Sensor models of the virtual rig: 6-axis force/torque sensor, encoder, robot motion."""

from __future__ import annotations

import gzip
import io
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .truth import EncoderTruth, FTSensorTruth

__all__ = ["MotionPlan", "default_formats", "encoder_columns", "ft_columns", "trapezoid_moves", "write_csv_gz"]


@dataclass(frozen=True, eq=False)
class MotionPlan:
    """Carrier motion sampled on a fine clock (true position, velocity, acceleration).

    Attributes
    ----------
    time_s, position_m, velocity_m_s, acceleration_m_s2 : ndarray
        Samples at 1 kHz from t = 0.
    """

    time_s: NDArray[np.float64]
    position_m: NDArray[np.float64]
    velocity_m_s: NDArray[np.float64]
    acceleration_m_s2: NDArray[np.float64]

    @property
    def duration_s(self) -> float:
        """Length of the record [s]."""
        return float(self.time_s[-1])


def trapezoid_moves(moves: list[tuple[float, float, float]], accel_m_s2: float,
                    rate_Hz: float = 1000.0) -> MotionPlan:
    """Carrier motion made of point-to-point moves with a trapezoidal velocity.

    Parameters
    ----------
    moves : list of (pause_before_s, target_m, speed_m_s)
        Each move waits ``pause_before_s`` and then goes to ``target_m`` at
        ``speed_m_s`` with acceleration ``accel_m_s2``; a final ``(pause, x, 0)``
        entry only holds.
    accel_m_s2 : float
        Acceleration limit of the stage.
    rate_Hz : float
        Output sample rate.

    Returns
    -------
    MotionPlan
    """
    t, x = 0.0, 0.0
    pieces: list[tuple[str, float, float, float, float, float]] = []
    for pause, target, speed in moves:
        if pause > 0:
            pieces.append(("hold", t, pause, x, 0.0, 0.0))
            t += pause
        if speed > 0 and target != x:
            d = abs(target - x)
            ta = speed / accel_m_s2
            if accel_m_s2 * ta * ta > d:        # triangular profile
                ta = float(np.sqrt(d / accel_m_s2))
                speed = accel_m_s2 * ta
            tc = (d - accel_m_s2 * ta * ta) / speed
            pieces.append(("move", t, 2 * ta + tc, x, float(np.sign(target - x)), speed))
            t += 2 * ta + tc
            x = target
    n = int(np.floor(t * rate_Hz + 1e-9)) + 1
    tt = np.arange(n) / rate_Hz
    pos, vel, acc = np.full(n, x), np.zeros(n), np.zeros(n)
    for kind, t0, dur, x0, sgn, vmax in pieces:
        m = (tt >= t0) & (tt < t0 + dur + 1e-12)
        tau = tt[m] - t0
        if kind == "hold":
            pos[m], vel[m], acc[m] = x0, 0.0, 0.0
            continue
        a = accel_m_s2
        ta = vmax / a
        tc = dur - 2 * ta
        p = np.where(tau < ta, 0.5 * a * tau**2,
                     np.where(tau < ta + tc, 0.5 * a * ta**2 + vmax * (tau - ta),
                              0.5 * a * ta**2 + vmax * tc + vmax * (tau - ta - tc)
                              - 0.5 * a * (tau - ta - tc) ** 2))
        v = np.where(tau < ta, a * tau, np.where(tau < ta + tc, vmax, vmax - a * (tau - ta - tc)))
        ac = np.where(tau < ta, a, np.where(tau < ta + tc, 0.0, -a))
        pos[m], vel[m], acc[m] = x0 + sgn * p, sgn * np.maximum(v, 0.0), sgn * ac
    return MotionPlan(tt, np.maximum(pos, 0.0), vel, acc)


def _bias_drift(rng: np.random.Generator, t: NDArray, bias_std: float, drift_std: float) -> NDArray:
    """Constant bias plus a slow drift (linear trend and a smooth random wander)."""
    bias = rng.normal(0.0, bias_std)
    rate = rng.normal(0.0, drift_std)
    # smooth wander: a few random low-frequency sinusoids (periods 30-300 s)
    per = rng.uniform(30.0, 300.0, 3)
    ph = rng.uniform(0.0, 2 * np.pi, 3)
    amp = rng.normal(0.0, drift_std * 20.0, 3)
    wander = sum(a * (np.sin(2 * np.pi * t / p + f) - np.sin(f)) for a, p, f in zip(amp, per, ph))
    return bias + rate * t + wander


def _quantise(x: NDArray, step: float) -> NDArray:
    return np.round(x / step) * step


def ft_columns(rng: np.random.Generator, time_s: NDArray, force_N: dict[str, NDArray],
               sensor: FTSensorTruth) -> dict[str, NDArray]:
    """Measured F/T channels from true loads: noise, bias, drift and quantisation.

    Parameters
    ----------
    rng : numpy.random.Generator
        Seeded generator of this recording.
    time_s : ndarray
        Sample times (1 kHz).
    force_N : dict
        True loads by column name (``Fx_N``, ``Fy_N``, ``Mz_Nm``...); missing
        channels are zero.
    sensor : FTSensorTruth
        Noise levels, resolution, bias and drift.

    Returns
    -------
    dict of ndarray
        ``time_s, Fx_N, Fy_N, Fz_N, Mx_Nm, My_Nm, Mz_Nm``.
    """
    out = {"time_s": time_s}
    for name in ("Fx_N", "Fy_N", "Fz_N", "Mx_Nm", "My_Nm", "Mz_Nm"):
        is_force = name.endswith("_N")
        noise = sensor.force_noise_N if is_force else sensor.torque_noise_Nm
        res = sensor.force_resolution_N if is_force else sensor.torque_resolution_Nm
        bias = sensor.bias_force_N if is_force else sensor.bias_torque_Nm
        drift = sensor.drift_force_N_s if is_force else sensor.drift_torque_Nm_s
        true = force_N.get(name, np.zeros_like(time_s))
        val = true + _bias_drift(rng, time_s, bias, drift) + rng.normal(0.0, noise, time_s.size)
        out[name] = _quantise(val, res)
    return out


def encoder_columns(rng: np.random.Generator, plan: MotionPlan, rotation_times_s: NDArray,
                    enc: EncoderTruth) -> dict[str, NDArray]:
    """Robot log at the encoder rate: quantised position, differentiated velocity, rotation.

    The stage follows the plan with a small servo jitter (low-passed white noise
    of std ``servo_jitter_mm``, far below what changes the simulated forces); the
    encoder quantises it.  The velocity is what the robot controller reports: the
    backward difference of the quantised position, averaged over
    ``velocity_filter_samples``.
    """
    step = int(round(1000.0 / enc.sample_rate_Hz))
    t = plan.time_s[::step]
    white = rng.standard_normal(t.size + 20)
    jitter = np.convolve(white, np.hanning(21), mode="valid")[: t.size]
    jitter *= enc.servo_jitter_mm / max(float(np.std(jitter)), 1e-300)
    pos_mm = _quantise(1e3 * plan.position_m[::step] + jitter, enc.resolution_mm)
    dv = np.concatenate([[0.0], np.diff(pos_mm) / np.diff(t)])
    k = max(int(enc.velocity_filter_samples), 1)
    vel = np.convolve(dv, np.ones(k) / k)[: dv.size]
    rot = 180.0 * np.searchsorted(np.asarray(rotation_times_s, float), t, side="right")
    return {"time_s": t, "position_mm": pos_mm, "velocity_mm_s": vel, "rotation_deg": rot}


def _fmt_for(step: float) -> str:
    digits = max(0, int(np.ceil(-np.log10(step) - 1e-9)))
    return f"%.{digits}f"


def write_csv_gz(path: Path, columns: dict[str, NDArray], formats: dict[str, str]) -> None:
    """Write columns as a gzip-compressed CSV with fixed formats and gzip mtime 0 (reproducible).

    Parameters
    ----------
    path : Path
        Output file (``.csv.gz``).
    columns : dict of ndarray
        Column name (with unit) to values, written in order.
    formats : dict of str
        printf format per column (e.g. ``"%.3f"``).
    """
    names = list(columns)
    data = np.column_stack([np.asarray(columns[n], float) for n in names])
    for j, n in enumerate(names):                         # round to the printed digits, no "-0"
        m = re.fullmatch(r"%\.(\d+)f", formats[n])
        if m:
            data[:, j] = np.round(data[:, j], int(m.group(1))) + 0.0
    buf = io.StringIO()
    np.savetxt(buf, data, fmt=[formats[n] for n in names], delimiter=",",
               header=",".join(names), comments="")
    raw = buf.getvalue().encode("ascii")
    with open(path, "wb") as fh, gzip.GzipFile(filename="", mode="wb", fileobj=fh, mtime=0,
                                              compresslevel=9) as gz:
        gz.write(raw)


def default_formats(sensor: FTSensorTruth | None = None, enc: EncoderTruth | None = None) -> dict[str, str]:
    """Compact printf formats exact to the resolution of each column."""
    s = sensor or FTSensorTruth()
    e = enc or EncoderTruth()
    f, m = _fmt_for(s.force_resolution_N), _fmt_for(s.torque_resolution_Nm)
    return {"time_s": "%.3f", "Fx_N": f, "Fy_N": f, "Fz_N": f, "Mx_Nm": m, "My_Nm": m, "Mz_Nm": m,
            "position_mm": _fmt_for(e.resolution_mm), "velocity_mm_s": "%.3f", "rotation_deg": "%.0f",
            "indenter_position_mm": _fmt_for(e.resolution_mm), "force_N": "%.3f"}

