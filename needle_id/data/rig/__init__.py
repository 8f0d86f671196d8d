"""The virtual rig: synthetic raw recordings with known ground truth.

The virtual rig makes a complete raw dataset in the layout of
``docs/datasets.md`` from a ground-truth TOML file, by running the needle-id
simulator and passing its outputs through models of the lab's sensors.  The
identification pipelines then read it exactly like lab data, and their
results can be compared with the truth.

A truth file's ``[model] callable = "module:function"`` renders the insertions
with any other model instead of the simulator (protocol:
:mod:`needle_id.data.rig.truth_model`, ``docs/datasets.md``).

>>> from needle_id.data.rig import synthesize_dataset
>>> synthesize_dataset("datasets/truth/demo-gelatin.toml", "datasets/demo-gelatin", seed=1)  # doctest: +SKIP

or ``needle-id dataset synth --truth datasets/truth/demo-gelatin.toml --out datasets/demo-gelatin --seed 1``.

Ground truth
------------
``datasets/truth/demo-gelatin.toml`` documents every key (schema: the frozen
dataclasses of :mod:`needle_id.data.rig.truth`; every key is optional, unknown
keys are errors).  Tissue = the ``gelatin`` preset with ``K_I0 = 6000 Pa
sqrt(m)`` (MODEL-NOTES "usable cutting scale", final deflection about 18.5 mm
at 5 mm/s with 8 modes).  The fully resolved truth -- seed, package version,
and per-trial actual values (K_s, C_s, K_I0, friction levels, rotation times,
final tip deflection, calibration board poses) -- is written to
``DIR/truth.toml``.  No pipeline reads it and the manifest does not reference it.

Simulation (no inverse crime)
-----------------------------
``SimulationSettings(n_modes=8, step_m=5e-5)``: more modes and a 4x finer step
than the fits use, plus sensor noise.  Trial-to-trial variation: K_s (4 %),
C_s (5 %), K_I0 (2 %) and the LuGre levels (3 %) are scattered per trial
(seeded; insertions scatter K_s, C_s, K_I0 and friction; cutting tests K_I0
and friction; friction tests friction only).  The carrier follows trapezoidal
moves (1000 mm/s^2); the carrier inertia in ``Fx`` uses that acceleration.

Sensors
-------
* **F/T** (1 kHz, ATI Nano-class): white noise 0.01 N / 1e-4 N m per axis,
  per-record residual bias after taring (std 0.015 N / 1.5e-4 N m), slow drift
  (linear, std 5e-5 N/s, plus a smooth wander of periods 30-300 s),
  quantisation 0.005 N / 5e-5 N m.  Axes: x axial (``Fx`` = simulator ``Fx``,
  positive pushing in), y lateral in the needle plane (positive = initial
  deflection side), z normal; ``Fz, Mx, My`` carry no load (noise, bias, drift).
* **Encoder / robot log** (500 Hz, same DAQ clock): position quantised to
  1 um after a 1 um servo jitter; ``velocity_mm_s`` is the robot's own
  backward difference averaged over 5 samples; ``rotation_deg`` steps by 180
  at each rotation.
* **Indenter** (1 kHz): ramp at 10 mm/s (500 mm/s^2) to 5, 8 and 10 mm, hold
  60 s.  Force = Sneddon flat punch (10 mm) with the hereditary integral of
  ``E(t) = E (1 + 0.9 e^(-t/0.8 s) + 0.5 e^(-t/6 s) + 0.25 e^(-t/30 s))``;
  long-time modulus = tissue E = 59.9 kPa, nu = 0.49; noise 0.01 N, bias, 1 mN steps.
* **Camera**: 1152 x 384 px grayscale at 60 fps, pinhole (f = 2850 px, about
  0.14 mm/px across a 162 x 54 mm field) with Brown-Conrady distortion
  (k1 = -0.18, k2 = 0.35, small tangential terms; about 5 px at the corners),
  3-D pose of the needle plane ``rvec``/``tvec``.  The needle (1.26 mm
  dark strip, square tip end) is drawn from ``result.shape`` along the
  needle, projected with ``cv2.projectPoints`` and filled with exact-area
  coverage (6 x 6 supersampling; the drawn tip is within 0.1 px of the projected
  simulated tip after XVID coding), Gaussian blur 0.9 px, sensor noise 1.2 grey levels, vignetting and
  a lighting gradient.  Distractors: gel surface (meniscus line, brighter air
  outside), the acrylic side wall of the box, an older curved insertion track
  and 14 bubbles; the grid template occludes the needle outside the gel in
  template runs.  Frames are XVID in ``frames.avi``; a camera frame is kept
  when the tip moved >= 0.6 mm since the last kept one (so at most about
  0.83 mm apart, at 50 mm/s) and every 0.25 s at rest.  ``frame_times``:
  ``frame`` numbers the kept frames in file order, ``time_s`` is the camera
  clock, ``k / fps`` for the camera's own frame counter ``k``;
  ``t_camera = t_daq + 0.137 s``.
* **Calibration**: ``board-00.png`` is the 9 x 6 inner-corner, 6 mm
  checkerboard lying in the needle plane (its inner corner (0, 0) is the origin
  of the needle-plane mm frame, x along the 9-corner rows, OpenCV's row-major
  corner order); ``board-01..10.jpg`` are tilted poses for the intrinsics.
  The manifest's ``[camera] entry_point_mm = [5, 14]`` and
  ``insertion_direction = [1, 0]`` give the insertion frame in those
  coordinates; positive deflection is along ``(-d_y, d_x)``.

Protocol (demo)
---------------
1 friction test (pre-insert at 10 mm/s to 70 mm, then ``60 + 10 cos`` mm with
the frequency sweeping 0.05 -> 0.2 Hz over 250 s, inside the cut path: LuGre
friction x inserted length + carrier inertia); 30 cutting tests (60 mm needle,
40 mm deep, 10 velocities 5-40 mm/s x 3 trials; cutting axial component +
friction); 3 relaxation tests; 31 insertions of the full 140 mm (5, 10, 20, 30,
40, 50 mm/s x 3; rotations at 40, 80, 40 & 80 mm at 5 mm/s x 3; template at 5
and 20 mm/s x 2); 1 calibration set.  Records start with 0.8 s at rest (for
taring) and end with 0.5 s at rest.

Reproducibility and size
------------------------
Every experiment draws from its own stream ``default_rng([seed,
crc32(id)])``, so the same seed gives byte-identical CSVs (gzip with mtime 0,
fixed formats), independent of which other experiments are in the protocol.
Videos are written by OpenCV's FFmpeg and are not guaranteed byte-identical
across OpenCV builds.  The demo is 21.5 MB in 202 files (videos 11 MB, 6385
frames; F/T and robot CSVs 9 MB) and takes about 2 minutes on one core.
"""

from .synth import synthesize_dataset, synthesize_from_truth
from .truth import Truth, load_truth

__all__ = ["Truth", "load_truth", "synthesize_dataset", "synthesize_from_truth"]
