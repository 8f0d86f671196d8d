"""What the 39 ex-vivo human liver recordings allow: friction, cutting, punctures, relaxation.

Data: T. L. de Jong and J. Dankelman (2017), read through
:mod:`needle_id.data.adapters.liver` (``Data0``-``Data19`` liver 1,
``Data20``-``Data38`` liver 2; 18G trocar needle; insertion at 5 mm/s to about
85 mm, hold of about a minute, retraction at 5 mm/s).  The folder is only read.

Every force is taken relative to the **sensor zero** ``F_pre`` = median force before
the insertion starts.  ``L`` is the stage position [m]; the force rises from the
first millimetre, so the needle starts at the surface and ``L`` is the inserted
length.  "Steady" means: speed within ``steady_tolerance`` (10 %) of the phase's
median speed (Savitzky-Golay velocity of the position, 0.3 s window).

Friction per unit length (retraction = friction only)
------------------------------------------------------
Over the steady retraction, leaving out the first ``retraction_skip_m`` (5 mm) of
travel (the force reverses from the relaxed hold value to friction over 2-3 mm, with
a stick-slip overshoot), the model ``-F = f_0 + q L`` is fitted by robust least
squares (soft-L1 loss, scale 0.05 N).  ``q`` [N/m] is the friction per unit inserted
length.  The intercept ``f_0`` (0.17-0.53 N) is reported separately: a negative force of
the same order also remains **after** the needle has left (-0.10 to -0.28 N, tissue
drag at the entry or sensor hysteresis); it does not scale with the inserted length.  A through-origin
estimator, the median of ``-F/L`` over ``L >= 20 mm``, is given for comparison.
The speed is constant (~5 mm/s), so only the level ``q = F_C + sigma_2 |v|`` at
5 mm/s is identifiable: Coulomb and viscous parts (and the LuGre bristle
parameters) cannot be separated.

Cutting force (insertion minus friction)
----------------------------------------
``F_cut(t) = F(t) - F_pre - q L(t)`` over the steady insertion, with ``q`` from the
same trial's retraction (friction assumed equal in both directions).  The baseline
cutting force is the median of ``F_cut`` between punctures: samples from
``pre_puncture_s`` (0.5 s) before each puncture peak to ``post_puncture_s``
(0.1 s) after the end of its drop are left out.  The slope of a robust line
``F_cut`` vs ``L`` is reported as a diagnostic (``cutting_trend_N_per_m``): a non-zero
slope means friction during insertion differs from friction during retraction.

Puncture detector (:func:`detect_punctures`)
--------------------------------------------
1. The force is smoothed with a running median of ``smooth_s`` (15 ms), which
   removes the sensor's noise bursts; the noise level ``sigma`` is 1.4826 MAD of
   the raw minus the smoothed force.
2. Candidates are local maxima of the smoothed force that are the maximum over the
   preceding ``window_s`` (200 ms).
3. A candidate is a puncture when the smoothed force falls by at least
   ``threshold = max(min_drop_N, noise_factor sigma)`` (0.05 N, 5 sigma) within
   ``window_s`` after the peak.  The drop is peak minus the minimum of the window.
4. Overlapping events (a peak inside the drop of a larger one) keep the larger
   drop.  Only the steady insertion is searched (the stage deceleration at the end
   makes the force fall without any puncture).
Reported per puncture: time, depth (stage position at the peak), peak force, drop
size and drop duration (peak to minimum; a drop that lasts longer than ``window_s``
is measured over ``window_s`` only, so slow drops are under-estimated).

Relaxation (hold phase)
-----------------------
The hold is fitted directly (block means of 50 ms, time from the hold start):

* Kelvin-Voigt: with ``x`` constant and ``dx/dt = 0`` the model force is constant,
  ``F = c_0`` -- it cannot relax (MODEL-NOTES 11).
* Standard linear solid (one Maxwell arm): ``F = F_inf + A exp(-t/tau)``, ``A >= 0``.
* 2-term Prony (diagnostic): ``F = F_inf + A_1 exp(-t/tau_1) + A_2 exp(-t/tau_2)``.

Some holds show sudden force steps (slips).  They are found in the residual of a
first SLS fit (difference of the medians over 100 ms before and after, at least
``min_step_N`` = 0.05 N and 6 sigma, not in the first second) and every model is
then refitted with one free Heaviside step per event, so the steps bias none of the
models; the steps are counted and reported.  All fits use soft-L1 robust loss; the
RMSE is the plain RMSE of the residual.  :func:`~needle_id.identify.fit_relaxation`
is not used: it models an indenter ramp, whereas the insertion ramp here is cutting
+ friction + punctures.

Fracture model
--------------
With a single velocity, ``V_l`` and ``m`` of (20)-(22) are **not identifiable** (no
number is given).  ``K_I0`` needs ``E``, which is unknown: only the apparent
``K_I0 / sqrt(E')`` at 5 mm/s is reported,
``sqrt(F_cut / (sin(alpha) w_c))``, assuming ``V << V_l`` (so ``K_ID = K_I0``; an
upper bound), ``w_c`` = 1.26 mm (18G outer diameter, the project's 18G preset) and
``alpha`` = 20 deg (the project's bevel angle; the trocar's tip angle is not
reported in the JSON, which says 0).  ``K_I0 = value x sqrt(E / (1 - nu^2))``.
The axial cutting energy per area ``F_cut / w_c`` [J/m^2] needs only ``w_c``.

Robustness: every trial is analysed inside ``try``; a failure is recorded (status
``"failed"`` and the reason) and the summary is made of the other trials.

Modules
-------
:mod:`.settings` (constants, :data:`QUANTITIES`, settings dataclasses),
:mod:`.punctures` (puncture detector), :mod:`.trial` (per-trial friction, cutting,
relaxation), :mod:`.summary` (:class:`LiverAnalysis`, summaries),
:mod:`.plots`, :mod:`.report` (Markdown report, result folder) and
:mod:`.pipeline` (:func:`analyse_liver`, the dataset-level entry point).
"""

from .pipeline import analyse_liver
from .punctures import detect_punctures
from .settings import DEFAULT_OUT, QUANTITIES, LiverSettings, PunctureDetector
from .summary import LiverAnalysis
from .trial import analyse_liver_trial

__all__ = [
    "DEFAULT_OUT",
    "QUANTITIES",
    "LiverAnalysis",
    "LiverSettings",
    "PunctureDetector",
    "analyse_liver",
    "analyse_liver_trial",
    "detect_punctures",
]
