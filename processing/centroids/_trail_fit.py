"""Maximum-likelihood fit of trailed stars, their common rate and overlapping trails:
:func:`fit_trails` (``process(..., method="trail_fit")``).

STATUS: usable

Each detection of the matched-filter trail detector
(:func:`~starbench.processing.detect_trails`, its mid-exposure positions as the start) is
fitted with its full trail model on the calibrated frame, the model of
:mod:`~starbench.processing.centroids._trail_crlb` (the paper's Eq. 8-12 made pixel-exact):

    mu_k = sum_i F_i g_k(p_i, omega) + B,

``g`` the time average over the star's exposure window of the pixel-integrated Gaussian
optical PSF (the camera's ``psf_sigma_px``) along the track ``p(t)`` that the rate ``omega``
draws through the camera's projection and lens distortion (``v(t) = R(-omega (t - t_ref))
v_ref``, Rodrigues; ``Camera.project`` / ``unproject``), with a rolling shutter's row
windows (each row integrates over its own ``[row_start_s, row_start_s + T]``); ``F_i`` the
star's signal (DN), ``B`` the local background (DN, one per group of trails), ``p_i`` the
star's position at its own mid-exposure instant (a rolling-shutter star: the middle of its
rows' window, :meth:`MotionBlur.window_at`).

Likelihood. The pixels are independent Gaussians of variance ``var_k = rms_k^2 + s_k / gain
+ (prnu s_k)^2`` (``s_k = max(F g_k, 0)``): ``rms_k`` the background mesh's rms of the
calibrated frame at the pixel (it holds everything signal-independent: read noise, dark and
sky shot noise, quantisation, the master dark's own noise and the fixed dark pattern the
master dark leaves), the second term the star's own shot noise when the conversion gain is
given (``gain_e_per_dn``; none without), the third its pixels' gain non-uniformity when
given (``prnu_frac``: no master flat applied). This is the Gaussian approximation of the
Poisson-Gaussian pixel that the bound of :mod:`~starbench.processing.centroids._trail_crlb`
uses (its Fisher matrix leaves out the variance's own dependence on the parameters, as here).
Maximising it is weighted least squares with the weights of the previous estimate
(iteratively reweighted, :data:`IRLS_PASSES` passes, the first from the detector's flux):
each pass is Levenberg-Marquardt on the normal equations (Marquardt's diagonal scaling) with
the model's analytic Jacobian (the erf profile's derivative chained through the track; the
track's own Jacobian, for the covariance and the rate, by central differences).
``scipy.optimize.least_squares`` (MINPACK) finds the same optima with ~27 model evaluations a
fit against ~9 here (10 deg/s frame, 29 detections). Within a
pass the track's shape is held and shifted with the position (its change over a pass's move
is 0.035 px per px at the star1000's 10 deg/s roll); each pass re-draws it exactly at the
new position, and a second pass is skipped when the first moved no position by
:data:`REPASS_PX` (or by :data:`REPASS_SIGMAS` of its own sigma, where larger: a faint
trail's redrawn track differs by a small fraction of its error) nor any flux changed its
peak pixel's variance by :data:`REPASS_VAR_FRAC` (a faint star's own shot noise hardly
weighs: its weights stay).

The model is evaluated by numba kernels (:func:`_group_models` in the fit,
:func:`_trail_kernel`, :func:`_shift_kernel`): per time sample only the pixels within 5 PSF
sigma + 1 px, the 1-D pixel-integrated Gaussian and its derivative tabulated every
:data:`PROFILE_STEP_PX` (linear interpolation: within ~2e-6 of the trail's peak of the erf
model, tested), the samples at most one PSF sigma apart along the track
(:data:`TIME_STEP_SIGMA`). The Levenberg-Marquardt loop itself is compiled
(:func:`_lm_fit`): a trial step's chi^2 from its model alone, the derivatives drawn and the
normal equations formed (:func:`_group_normal`, the whitened Jacobian through BLAS) only for
a step taken and not the converging one, a refused step retried at a damping that changes
it (:data:`LM_LAMBDA_REFUSED`); the tracks (:func:`trail_track`) are one compiled loop for
an undistorted camera and go through ``Camera.unproject`` / ``project`` with a distortion.
A lone star's pass under a global shutter (the usual group) is one compiled call from its
box to the fitted parameters (:func:`_fit_lone`); the covariance's exact-track Jacobian
(:func:`_jacobian_columns`), a lone star's spike test (:func:`_spike_kernel`) and the PSF
width score (:func:`_width_kernel`) are compiled as well, each the numpy expressions it
replaced in their order (the width score's pseudo-inverse and sums to ~1e-14, tested).
Where the time goes (a 20 deg/s frame about x, 19 trails of ~380 px): the model and normal
equations of the ~270 LM evaluations; on a 10 deg/s roll frame (100 short trails, 93
groups), the residual-trail search's FFTs and the per-group Python around the compiled
parts. The first pass's window reaches :data:`INIT_MARGIN_PX` or :data:`INIT_MARGIN_LENGTH`
of the trail beyond the detector's track at both ends (its position along a trail is
heavy-tailed).

The start along a long trail. Along a trail the likelihood is informed by the trail's two
ends only: beyond the PSF's reach of its optimum, chi^2 against the offset s is a random
walk with a drift of ~2 SNR^2 / L per px (``|s|`` px of trail off the data at either end,
each px ~SNR^2 / L), which at SNR 10-30 on 250 px trails has local minima every few px, and
Levenberg-Marquardt stops at the first (started 20 px off at SNR 30 it stayed 12.6 px off).
A lone trail's first pass therefore starts from the best of a 1-D scan of its reference
instant over +- :data:`SCAN_REACH_LENGTH` of the trail (:func:`_along_scan`: the F-profiled
chi^2 from the PSF-weighted data along the track, a cumulative sum), when that is
:data:`SCAN_MIN_MOVE_SIGMAS` PSF sigmas away and :data:`SCAN_MIN_GAIN` better (10 frames of
20 deg/s about x: 8 of 107 trails at oracle SNR 5-20 had been left 10-117 px off at a local
optimum, the detector's start one of them 117 px off; the scan costs ~9 ms of a ~70 ms fit
at 10 deg/s about x, one core). The same
drift sets the estimate's own scale there: a change point, whose maximum-likelihood error
has an RMS of sqrt(26) / mu for a drift mu = 2 SNR^2 / L (two-sided Brownian motion with
drift, Ibragimov & Has'minskii 1981, Ch. VII), ~2.5 L / SNR^2 px against the Fisher bound's
sqrt(sqrt(pi) sigma L) / SNR; the two meet near SNR ~ sqrt(2 L / sigma) (22 for 250 px at
sigma 1 px), and below it no estimator reaches the bound (the measured along-trail RMS /
CRLB of 2-5 at SNR 5-20 on 250 px trails is that regime, the fit at its global optimum).

Deblending. Trails whose windows (the track's box grown by 5 PSF sigma + 1 px, at the
detector's positions) overlap are fitted together, one group, one background, the residuals
over the union of their windows. With ``prune_snr`` (``process`` gives the detector's
threshold) a group is screened first: its brightest member (the detector's SNR) is fitted
alone, and each next one is kept only when its matched-filter SNR on the residual of those
kept reaches ``prune_snr`` (:func:`_screen`); the trail detector reports some long trails
twice (two excursions of one trail), and the second copy finds no light left. In the joint
fit of those kept, the member whose fitted flux over its sigma is lowest is dropped while
that is below ``prune_snr``, and the group refitted (``info['n_pruned']`` counts both);
a detection fitted alone is dropped when its F / sigma is :data:`SINGLE_PRUNE_MARGIN_SIGMA`
below ``prune_snr`` (a noise excursion of z that no trail of the template's shape explains).
The screening cut the fit of a 20 deg/s frame about x (29 detections, 14 second copies)
from 1.56 s to 0.61 s on the loaded machine, the same stars kept.

Residual trails. The sky holds stars the detector does not report (fainter than its
threshold, or merged with a brighter trail); their light on a detected trail biases its
fit (on noiseless star1000 frames every detected star fitted alone is exact to 2e-4 of
its bound, while the same stars on the full sky are off by up to 0.95 of it across).
With ``residual_snr`` (``process`` gives the detector's threshold) each fitted group's
residual over its box is searched with the matched filter of the brightest member's trail
at the rate (its SNR map ``sum(t r / var) / sqrt(sum(t^2 / var))``, FFT correlations,
``var`` the pixel variances at the fit), away from the members' own tracks
(:data:`RESIDUAL_EXCLUDE_SIGMAS`); a peak at or above the threshold becomes a nuisance
member (position, flux) of the group, which is refitted, up to :data:`MAX_RESIDUAL_TRAILS`
times. They take part in the rate's refinement; those whose fitted flux over its sigma
reaches the threshold at the end are reported as detections (``residual_trail`` True: the
same matched-filter test as the detector's, on the residual of the trails fitted; on 20 frames
of 1-2 deg/s about z the detector had missed 22-24 stars 1.3-3 px from a brighter one), the
others not (``info['n_residual_trails']`` counts all, ``n_residual_reported`` those
reported). A detection whose flux the residual trails took (F / sigma
:data:`SINGLE_PRUNE_MARGIN_SIGMA` below ``prune_snr``: a piece of a brighter trail cut by the
frame's edge, at 10 deg/s) is dropped. Most contaminating neighbours are far below
any threshold (on noiseless star1000 frames the strongest residual trail of a group
reaches 2.4 sigma), so this removes only part of the crowding error.

The common rate. With an uncertain rate (``Rate.sigma_rad_s`` > 0: a gyro's reading) the
three components of omega are refined jointly over all trails after the per-group fits:
Gauss-Newton steps of the whole frame's least squares plus the gyro prior
``|omega - omega_gyro|^2 / sigma^2``, each step solved through the Schur complement on omega
(each group's own parameters eliminated: the reduced system ``sum_g (C_g - B_g^T A_g^-1 B_g)
+ I / sigma^2``, as in bundle adjustment), the groups' parameters then updated
(at most :data:`RATE_STEPS` steps, stopping when every component moves by less than
:data:`RATE_TOL` of its own sigma). The
refined rate and its covariance (the inverse reduced system) are returned; with the rate
known exactly (sigma 0) it is not refined.

Covariance. The Gauss-Newton (Fisher at the fit) covariance of each star's mid-exposure
position, with its flux, the background, and (refined rate) the rate marginalised:
``A^-1 + A^-1 B S^-1 B^T A^-1`` per group; the exposure-start position (the track at the
window's start) carries it through the track's Jacobian, rate terms included. For a lone
scanned trail the variance along it is at least the second moment of the scan's profile
likelihood ``exp(-chi^2 / 2)`` about its best: the Fisher curvature at the optimum describes
only the regular regime, and a flat or many-minima profile (the change-point regime above)
spreads the estimate wider: where the profile's is :data:`SCAN_COV_FACTOR` times the
Fisher's or more, it replaces it (for a location family with a flat prior, the posterior's
second moment about an equivariant estimate is its mean squared error, on average).

Spikes. After a group's fit (residual trails included), a pixel far above the model
(:data:`SPIKE_SIGMA`) and sharper than the optical PSF allows (:data:`SPIKE_RATIO` times
its neighbours' median residual) is a cosmic-ray hit or a hot pixel's shot noise; it is
censored as a saturated one and the group refitted (``info['n_spike_groups']``). A 2-px
cosmic-ray track on the end of a V = 5 trail (star1000, 5 deg/s about z) had pulled its fit
10.7 bounds along the trail.

PSF width test. A cosmic-ray track the sharp-pixel mask misses (its charge shared over 2-4
pixels, faint) can still pass the detector's threshold, but the optics cannot make it: it is
sharper than the PSF. After the final fit each member is tested against a wider or narrower
PSF by the score (Rao) test of the PSF sigma (:func:`_width_scores`): with ``h`` the
model's derivative by the PSF sigma (flux times dg/dsigma, forward difference), made
orthogonal under the weights ``1 / var`` to the group's nuisances (each member's flux and
position, the background), ``psf_width_z = h^T W r / sqrt(h^T W h)`` (r the residual) is
N(0, 1) on a star to first order (Rao 1948; Kay vol. II, Sec. 6.6). A detection with
``psf_width_z < -PSF_WIDTH_REJECT_SIGMA`` (3.09: at most
:data:`PSF_WIDTH_FALSE_REJECT` = 1e-3 of real stars) that also asks for a PSF narrower than
:data:`PSF_WIDTH_MIN_FRACTION` of the optics' (``psf_width_dsigma``, the one-step width
change in PSF sigmas, below -0.25: a bright star's small model error is significant but
small) is dropped (``info['n_width_rejected']``). On 20 star1000 frames at
1 deg/s about z the matched detections had ``psf_width_z`` mean -0.01, sd 1.04 (5,330;
N(0, 1) at every SNR band up to 100, mean +1.1 above), the cosmic-ray false ones -1.8 to
-5.6. After it the lone detection's rule (F / sigma :data:`SINGLE_PRUNE_MARGIN_SIGMA` below
``prune_snr``) is applied again on the final fit: a spike's censoring can take a detection's
light away after that rule first ran.

Saturation. Pixels the ADC clipped (``saturated``, read on the raw frame by ``process``)
get zero weight (an infinite variance): their value is the ADC's top, not the signal, and
the censored likelihood ``P(signal >= level)`` is flat in the position over a saturated
core, so they carry ~no position information (the bound drops the same pixels). The
simulated sensors do not bloom (charge above the full well is lost, not spilled), so the
neighbours of a saturated pixel keep their weight.

The fit runs in float64 on ~10^3 pixels a star. A fit whose position leaves its window or
whose flux is not positive keeps the detector's position, with the detector's error scale
(:func:`~starbench.processing.position_sigma_px`) as an isotropic covariance; such fits and
those that stopped before converging are flagged ``fit_ok = False``.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pandas as pd
from scipy.special import ndtri

from ._trail_crlb import WINDOW_SIGMAS

__all__ = ["GN_MAX_STEP_PX", "INIT_MARGIN_LENGTH", "INIT_MARGIN_PX", "IRLS_PASSES",
           "RATE_STEPS", "TrailFit", "add_trail_models", "fit_trails", "forced_trail_z",
           "gauss_newton_trails", "trail_box", "trail_boxes", "trail_track", "unit_trail_box"]

#: weighted least-squares passes, the pixel variances re-evaluated at each pass's estimate
IRLS_PASSES = 2
#: Levenberg-Marquardt iterations of one group's fit at most, and its convergence: every
#: position step below POSITION_TOL_PX and every relative flux step below 1e-5
MAX_ITERATIONS = 30
MAX_EVALUATIONS = 60
POSITION_TOL_PX = 1e-3
CHI2_TOL = 1e-2
#: the damping a refused Levenberg-Marquardt step is retried with at least: with
#: Marquardt's diagonal scaling a lambda below ~1e-2 changes the step by under 1 %, so the
#: retries at 1e-4 .. 1e-2 after a refusal (two in five trials on the star1000 at 10 deg/s)
#: repeat a step already refused
LM_LAMBDA_REFUSED = 0.1
#: a further pass is skipped when no position moved by more than REPASS_PX (px) and no
#: star's flux change moved its peak pixel's variance (its shot noise and gain
#: non-uniformity) by more than REPASS_VAR_FRAC of that pixel's variance in the last: its
#: weights and tracks would be the same to ~1 %
REPASS_PX = 0.5
REPASS_VAR_FRAC = 0.01
#: ... or moved by less than this many of its own position sigma (the pass's, x and y
#: together): a faint trail's position wanders along by px within its error
REPASS_SIGMAS = 1.0
#: joint Gauss-Newton steps of the rate over all trails
RATE_STEPS = 10
#: ... stopping when every rate component moves by less than this many of its sigmas
RATE_TOL = 0.05
#: the first pass's window reaches this far (px) beyond the detector's track at both ends
#: (its mid-exposure position along the trail is off by ~2 L / SNR^2 px, heavy-tailed)
INIT_MARGIN_PX = 6.0
#: ... or this fraction of the trail's length where longer
INIT_MARGIN_LENGTH = 0.25
#: largest focal-plane step between the model's time samples, in PSF sigmas: a Gaussian
#: sampled at step d sums with a relative ripple ~2 exp(-2 pi^2 sigma^2 / d^2) (Poisson
#: summation), 5e-9 at d = sigma
TIME_STEP_SIGMA = 1.0
#: central-difference steps of the track Jacobian (px; rad/s)
FD_STEP_PX = 1e-3
FD_STEP_RAD_S = 1e-6
#: instants of the exposure at which :func:`trail_boxes` reads a track's extent
BOX_SAMPLES = 9
#: :func:`gauss_newton_trails` reports a step longer than this (px) as not converged: the
#: linearisation about the fitted position holds for a small change of the data only
GN_MAX_STEP_PX = 0.5
#: residual trails (undetected neighbours) added to one group at most
MAX_RESIDUAL_TRAILS = 3
#: a detection fitted alone is dropped when its flux over sigma falls this far below
#: ``prune_snr`` (the detector's threshold): z and F / sigma_F measure one amplitude on the
#: same pixels but for z's search over positions (its upward bias) and the fit's shot noise
#: and position-flux covariance; on 20 frames each of 1, 2 deg/s about z and 10 deg/s about
#: x the matched detections with z < u + 2 had z - F / sigma_F <= 1.76 (3,655 of them, none
#: below u - 1.3), while two noise excursions at z ~ 8 (one at the frame's edge) fitted to
#: 1.4 and 1.9: no trail of the template's shape there
SINGLE_PRUNE_MARGIN_SIGMA = 2.0
#: ... none within this many PSF sigma (+ 0.5 px) of a member's track
RESIDUAL_EXCLUDE_SIGMAS = 2.0
#: a rolling-shutter star's samples reach this many row times beyond its window
ROLLING_MARGIN_ROWS = 8.0
#: a pixel this many sigma above a group's fitted model, and SPIKE_RATIO times the median of
#: its 8 neighbours' residuals, is a spike (a cosmic-ray hit, a hot pixel's shot noise) and
#: is censored: the optical PSF (sigma >= 1 px) keeps a star's neighbour pixels at >= 0.37 of
#: its peak (a median >= 0.49), a 1-2 px cosmic-ray track leaves them near 0
SPIKE_SIGMA = 5.0
SPIKE_RATIO = 3.0
#: relative step of the PSF sigma for the width test's forward-difference derivative
#: (:func:`_width_scores`)
PSF_WIDTH_STEP = 0.01
#: a detection whose PSF width score (:func:`_width_scores`, N(0, 1) on a star) is below
#: -PSF_WIDTH_REJECT_SIGMA is sharper than the optics can make it and is dropped: the
#: one-sided N(0, 1) quantile of PSF_WIDTH_FALSE_REJECT, the fraction of real stars the test
#: may drop (module notes, "PSF width test")
PSF_WIDTH_FALSE_REJECT = 1e-3
PSF_WIDTH_REJECT_SIGMA = float(-ndtri(PSF_WIDTH_FALSE_REJECT))
#: ... and only when the width it asks for (``psf_width_dsigma``, one Gauss-Newton step) is
#: below this fraction of the optics' PSF: the model's own width error (a rate error's
#: shorter trail, a PSF that varies over the field) makes a bright star's score significant
#: while its width stays within a few % (a 2,000 DN static star under a 1.7 px trail model),
#: a cosmic-ray track's charge sits in ~1 px (bilinear, sigma ~0.3-0.4 px; the 1 deg/s
#: about z tracks asked for -0.47 to -0.94)
PSF_WIDTH_MIN_FRACTION = 0.75
#: the along-trail scan of a lone trail's first pass (:func:`_along_scan`): trails of at
#: least SCAN_MIN_LENGTH_SIGMAS PSF sigmas, offsets to SCAN_REACH_LENGTH of the trail's length
#: either way in steps of SCAN_STEP_SIGMA PSF sigmas; the start moves to the scan's best when
#: that is more than SCAN_MIN_MOVE_SIGMAS PSF sigmas away and lowers chi^2 by SCAN_MIN_GAIN
SCAN_MIN_LENGTH_SIGMAS = 20.0
SCAN_REACH_LENGTH = 0.5
SCAN_STEP_SIGMA = 0.5
SCAN_MIN_MOVE_SIGMAS = 2.0
SCAN_MIN_GAIN = 1.0
#: the along-trail variance is the scan's profile-likelihood variance where that exceeds the
#: Fisher variance by this factor (module notes, "Covariance"): below it the two agree to
#: the scan's own approximations (its grid, its variance without the star's shot noise;
#: 1.11x the Fisher's median sigma at SNR 30 on 30 px trails, where the Fisher is exact)
SCAN_COV_FACTOR = 1.5
#: ... looked for in a group's members of F / sigma_F below SCAN_COV_SNR sqrt(L / sigma):
#: above it the change point's RMS error 2.5 L / SNR^2 is below the Fisher bound
#: sqrt(sqrt(pi) sigma L) / SNR (module notes, "The start along a long trail")
SCAN_COV_SNR = 2.0


#: the pixel-integrated Gaussian profile and its derivative are tabulated at this step (px)
#: and interpolated linearly: error <= step^2 / 8 x max |G''| ~ 1e-6 of the peak
PROFILE_STEP_PX = 1.0 / 256.0


@numba.njit(cache=True, nogil=True)
def _sample_box(x, y, h, w, reach, m):  # pragma: no cover
    """The pixels (c0..c1, r0..r1) of an h x w box within ``m`` px of the sample at (x, y)
    (box coordinates); empty (c1 < c0) when the sample lies more than ``reach`` px out."""
    if not (x > -reach and x < w - 1 + reach and y > -reach and y < h - 1 + reach):
        return 0, -1, 0, -1
    c0 = max(int(math.floor(x)) - m, 0)
    c1 = min(int(math.floor(x)) + m + 1, w - 1)
    r0 = max(int(math.floor(y)) - m, 0)
    r1 = min(int(math.floor(y)) + m + 1, h - 1)
    return c0, c1, r0, r1


@numba.njit(cache=True, nogil=True)
def _profile_run(pos, k0, k1, tab_g, tab_d, tab_u0, tab_inv, gv, dv):  # pragma: no cover
    """The 1-D profile ``G(k - pos)`` and ``dG/dx`` for the pixels k0..k1 into ``gv``, ``dv``
    (index k - k0), linearly interpolated in the tables (zero outside them)."""
    nt = tab_g.size
    for k in range(k0, k1 + 1):
        f = (k - pos - tab_u0) * tab_inv
        i = int(f)
        if i < 0 or i >= nt - 1:
            gv[k - k0] = 0.0
            dv[k - k0] = 0.0
            continue
        a = f - i
        gv[k - k0] = tab_g[i] + a * (tab_g[i + 1] - tab_g[i])
        dv[k - k0] = tab_d[i] + a * (tab_d[i + 1] - tab_d[i])


@numba.njit(cache=True, nogil=True)
def _trail_kernel(xs, ys, wts, jac, gate, row0, col0, h, w, reach, tab_g, tab_d,
                  tab_u0, tab_inv):  # pragma: no cover
    """The unit-flux trail ``g`` (h, w) on the box at (row0, col0) and ``dg`` (p, h, w) for
    the track Jacobian ``jac`` (n, 2, p): the sum over time samples of the weight times the
    pixel-integrated Gaussian, each sample touching only the pixels within ``reach`` px
    (the model of :func:`~starbench.processing.trail_model`, whose full outer products cost
    the whole box per sample). The 1-D profile ``G(c - x)`` and ``dG/dx`` come from the
    tables ``tab_g``, ``tab_d`` (step ``1 / tab_inv`` from ``tab_u0``), linearly
    interpolated. ``gate`` (h, n): 1 where the row integrates at the sample."""
    n = xs.size
    p = jac.shape[2]
    g = np.zeros((h, w))
    dg = np.zeros((p, h, w))
    m = int(math.ceil(reach))
    gx = np.empty(2 * m + 2)
    dx = np.empty(2 * m + 2)
    gy = np.empty(2 * m + 2)
    dy = np.empty(2 * m + 2)
    for t in range(n):
        x = xs[t] - col0
        y = ys[t] - row0
        c0, c1, r0, r1 = _sample_box(x, y, h, w, reach, m)
        if c1 < c0 or r1 < r0:
            continue
        _profile_run(x, c0, c1, tab_g, tab_d, tab_u0, tab_inv, gx, dx)
        _profile_run(y, r0, r1, tab_g, tab_d, tab_u0, tab_inv, gy, dy)
        wt = wts[t]
        nc = c1 - c0 + 1
        for r in range(r0, r1 + 1):
            gf = gate[r, t]
            if gf == 0.0:
                continue
            a = wt * gf * gy[r - r0]
            b = wt * gf * dy[r - r0]
            # unit-stride runs, one plane each (vector code; :func:`_group_models`)
            for c in range(nc):
                g[r, c0 + c] += a * gx[c]
            for k in range(p):
                jx, jy = jac[t, 0, k], jac[t, 1, k]
                dk = dg[k]
                for c in range(nc):
                    dk[r, c0 + c] += (a * dx[c]) * jx + (b * gx[c]) * jy
    return g, dg


@numba.njit(cache=True, nogil=True)
def _shift_kernel(xs, ys, wts, gate, gated, row0, col0, h, w, reach, tab_g, tab_d, tab_u0,
                  tab_inv, with_d):  # pragma: no cover
    """:func:`_trail_kernel` for the Jacobian of a shift of the whole track (dx/dx_ref = 1,
    dy/dy_ref = 1): (g, dg/dx, dg/dy), each (h, w); ``gated`` False ignores ``gate``;
    ``with_d`` False: g alone (the same sums), the derivatives (1, 1) zeros."""
    n = xs.size
    g = np.zeros((h, w))
    gdx = np.zeros((h, w) if with_d else (1, 1))
    gdy = np.zeros((h, w) if with_d else (1, 1))
    m = int(math.ceil(reach))
    gx = np.empty(2 * m + 2)
    dx = np.empty(2 * m + 2)
    gy = np.empty(2 * m + 2)
    dy = np.empty(2 * m + 2)
    for t in range(n):
        x = xs[t] - col0
        y = ys[t] - row0
        c0, c1, r0, r1 = _sample_box(x, y, h, w, reach, m)
        if c1 < c0 or r1 < r0:
            continue
        _profile_run(x, c0, c1, tab_g, tab_d, tab_u0, tab_inv, gx, dx)
        _profile_run(y, r0, r1, tab_g, tab_d, tab_u0, tab_inv, gy, dy)
        wt = wts[t]
        nc = c1 - c0 + 1
        for r in range(r0, r1 + 1):
            gf = gate[r, t] if gated else 1.0
            if gf == 0.0:
                continue
            a = wt * gf * gy[r - r0]
            # unit-stride runs, one array each (vector code; :func:`_group_models`)
            for c in range(nc):
                g[r, c0 + c] += a * gx[c]
            if not with_d:
                continue
            b = wt * gf * dy[r - r0]
            for c in range(nc):
                gdx[r, c0 + c] += a * dx[c]
            for c in range(nc):
                gdy[r, c0 + c] += b * gx[c]
    return g, gdx, gdy


def trail_model_shift(x_px, y_px, *, psf_sigma_px, rows, cols, weights, row_open=None):
    """The unit-flux trail on a contiguous box and its derivatives by a shift of the whole
    track (:func:`_shift_kernel`).

    Parameters
    ----------
    x_px, y_px : array_like, shape (n,)
        The star's focal-plane position at n time samples, px.
    psf_sigma_px : float
        Gaussian optical PSF sigma, px, pixel-integrated.
    rows, cols : array_like of int
        The box's consecutive pixel rows (y) and columns (x).
    weights : array_like, shape (n,)
        Fraction of the exposure each sample stands for.
    row_open : array_like, shape (len(rows), n), optional
        1 where the row integrates at the sample, 0 where not (rolling shutter); default
        all open.

    Returns
    -------
    g, dg_dx, dg_dy : ndarray, shape (h, w)
        The model and its derivatives by the track's shift in x and y (per px).
    """
    rows = np.asarray(rows)
    cols = np.asarray(cols)
    h, w = rows.size, cols.size
    gated = row_open is not None
    gate = (np.ascontiguousarray(row_open, dtype=np.float64) if gated
            else np.zeros((1, 1)))
    reach = WINDOW_SIGMAS * float(psf_sigma_px) + 1.0
    gt, dt, u0, inv = _profile_table(psf_sigma_px)
    return _shift_kernel(np.ascontiguousarray(x_px, dtype=np.float64),
                         np.ascontiguousarray(y_px, dtype=np.float64),
                         np.ascontiguousarray(weights, dtype=np.float64), gate, gated,
                         int(rows[0]), int(cols[0]), h, w, reach, gt, dt, u0, inv, True)


_TABLES: dict = {}


def _profile_table(sigma: float):
    """(G, dG/dx, u0, 1/step) of the pixel-integrated Gaussian of ``sigma`` at offsets
    u = c - x from ``u0`` to ``-u0`` (px), cached by sigma."""
    key = float(sigma)
    if key not in _TABLES:
        from scipy.special import erf

        reach = WINDOW_SIGMAS * key + 1.0
        u0 = -(math.ceil(reach) + 2.0)
        u = np.arange(u0, -u0 + PROFILE_STEP_PX / 2, PROFILE_STEP_PX)
        s2 = math.sqrt(2.0) * key
        b, a = (u + 0.5) / s2, (u - 0.5) / s2
        gtab = 0.5 * (erf(b) - erf(a))
        dtab = -(np.exp(-b * b) - np.exp(-a * a)) / (math.sqrt(math.pi) * s2)
        if len(_TABLES) > 8:
            _TABLES.clear()
        _TABLES[key] = (gtab, dtab, u0, 1.0 / PROFILE_STEP_PX)
    return _TABLES[key]


def trail_model_fast(x_px, y_px, *, psf_sigma_px, rows, cols, weights, jac, row_open=None):
    """:func:`~starbench.processing.trail_model` on a contiguous box by :func:`_trail_kernel`.

    Parameters
    ----------
    x_px, y_px : array_like, shape (n,)
        The star's focal-plane position at n time samples, px.
    psf_sigma_px : float
        Gaussian optical PSF sigma, px, pixel-integrated.
    rows, cols : array_like of int
        The box's consecutive pixel rows (y) and columns (x).
    weights : array_like, shape (n,)
        Fraction of the exposure each sample stands for.
    jac : array_like, shape (n, 2, p)
        ``d(x, y)(t) / d theta`` of the p track parameters.
    row_open : array_like, shape (len(rows), n), optional
        1 where the row integrates at the sample, 0 where not; default all open.

    Returns
    -------
    g : ndarray, shape (h, w)
        The unit-flux model.
    dg : ndarray, shape (p, h, w)
        Its derivatives by the track parameters.
    """
    rows = np.asarray(rows)
    cols = np.asarray(cols)
    h, w = rows.size, cols.size
    x = np.ascontiguousarray(x_px, dtype=np.float64)
    gate = (np.ones((h, x.size)) if row_open is None
            else np.ascontiguousarray(row_open, dtype=np.float64))
    reach = WINDOW_SIGMAS * float(psf_sigma_px) + 1.0
    gt, dt, u0, inv = _profile_table(psf_sigma_px)
    return _trail_kernel(x, np.ascontiguousarray(y_px, dtype=np.float64),
                         np.ascontiguousarray(weights, dtype=np.float64),
                         np.ascontiguousarray(jac, dtype=np.float64), gate, int(rows[0]),
                         int(cols[0]), h, w, reach, gt, dt, u0, inv)


class TrailFit:
    """What :func:`fit_trails` returns.

    Attributes
    ----------
    detections : DataFrame
        One row per detection (module notes for the columns).
    omega_rad_s : ndarray, shape (3,)
        The refined (or given) rate, rad/s, sensor frame.
    omega_cov : ndarray, shape (3, 3)
        Its covariance, rad^2/s^2 (zeros when the rate was known).
    info : dict
        Counts of the fit.
    """

    __slots__ = ("detections", "omega_rad_s", "omega_cov", "info")

    def __init__(self, detections, omega_rad_s, omega_cov, info):
        self.detections = detections
        self.omega_rad_s = omega_rad_s
        self.omega_cov = omega_cov
        self.info = info


def trail_track(camera, x_ref, y_ref, t_ref_s, omega_rad_s, times_s):
    """The image tracks of stars seen at (x_ref, y_ref) at ``t_ref_s``.

    The sensor turns with omega, so a fixed star's sensor-frame direction is
    ``v(t) = R(-omega (t - t_ref)) v_ref`` (Rodrigues), through the camera's ``unproject`` /
    ``project`` (distortion included).

    Parameters
    ----------
    camera : starbench.scenes.Camera
        The camera (intrinsics and distortion).
    x_ref, y_ref : array_like (k,)
        The stars' image positions at ``t_ref_s`` (px).
    t_ref_s : float
        The instant of those positions (s from the exposure start).
    omega_rad_s : array_like (3,) or (k, 3)
        Angular rate (rad/s, sensor frame), one for all stars or one each.
    times_s : array_like (n,)
        The instants to sample (s from the exposure start).

    Returns
    -------
    x, y : ndarray (k, n)
        The tracks (px).
    """
    t = np.asarray(times_s, float).reshape(1, -1) - float(t_ref_s)
    if np.ndim(x_ref) == 0 and np.ndim(omega_rad_s) == 1 and not camera.is_distorted:
        # one star (a few hundred calls a frame): :func:`_track_rows`' pinhole branch on the
        # same arrays, without its reshaping wrappers
        cx, cy = camera.principal_point_px
        return _pinhole_tracks(np.array([float(x_ref)]), np.array([float(y_ref)]),
                               np.ascontiguousarray(np.asarray(omega_rad_s, float)
                                                    .reshape(1, 3)), t, float(cx), float(cy),
                               float(camera.focal_length_px))
    xr = np.atleast_1d(np.asarray(x_ref, float))
    dt = t if xr.size == 1 else np.repeat(t, xr.size, axis=0)
    return _track_rows(camera, xr, y_ref, omega_rad_s, dt)


def _track_rows(camera, x_ref, y_ref, omega_rad_s, dt_s):
    """:func:`trail_track` with each star's own instants: ``dt_s`` (k, n) the times from
    each star's reference instant (s); returns x, y (k, n) px."""
    xr = np.atleast_1d(np.asarray(x_ref, float))
    yr = np.atleast_1d(np.asarray(y_ref, float))
    w = np.asarray(omega_rad_s, float)
    w = (np.repeat(w.reshape(1, 3), xr.size, axis=0) if w.ndim == 1
         else np.ascontiguousarray(w.reshape(-1, 3)))
    dt = np.ascontiguousarray(dt_s, np.float64)
    if not camera.is_distorted:  # the pinhole's projection compiled with the rotation
        cx, cy = camera.principal_point_px
        if yr.size != xr.size:
            yr = np.broadcast_to(yr, xr.shape)
        return _pinhole_tracks(np.ascontiguousarray(xr.reshape(-1)),
                               np.ascontiguousarray(yr.reshape(-1)),
                               w, dt, float(cx), float(cy), float(camera.focal_length_px))
    v = np.ascontiguousarray(camera.unproject(xr, yr).reshape(-1, 3))     # (k, 3)
    return camera.project(_rotate_tracks(v, w, dt))


@numba.njit(cache=True, nogil=True)
def _pinhole_tracks(xr, yr, w, dt, cx, cy, f):  # pragma: no cover
    """:func:`_track_rows` for an undistorted camera: ``Camera.unproject`` (the unit
    direction of ((x - cx) / f, (y - cy) / f, 1)), :func:`_rotate_tracks` and
    ``Camera.project`` (``cx + f X / Z``, NaN behind the camera), the same operations in
    the same order, in one loop."""
    k = xr.size
    n = dt.shape[1]
    v = np.empty((k, 3))
    for i in range(k):
        xn = (xr[i] - cx) / f
        yn = (yr[i] - cy) / f
        nrm = math.sqrt(xn * xn + yn * yn + 1.0)
        v[i, 0], v[i, 1], v[i, 2] = xn / nrm, yn / nrm, 1.0 / nrm
    vt = _rotate_tracks(v, w, dt)
    x = np.empty((k, n))
    y = np.empty((k, n))
    for i in range(k):
        for j in range(n):
            z = vt[i, j, 2]
            if z > 0:
                inv = 1.0 / z
                x[i, j] = cx + f * vt[i, j, 0] * inv
                y[i, j] = cy + f * vt[i, j, 1] * inv
            else:
                x[i, j] = np.nan
                y[i, j] = np.nan
    return x, y


@numba.njit(cache=True, nogil=True)
def _rotate_tracks(v, w, dt):  # pragma: no cover
    """``v(t) = R(-|w| dt, w / |w|) v`` (Rodrigues) for each of the k directions ``v``
    (k, 3) and rates ``w`` (k, 3) at its n times ``dt`` (k, n) from its reference instant:
    (k, n, 3). One compiled loop in place of numpy's per-call overhead on these small
    arrays (:func:`trail_track`)."""
    k = v.shape[0]
    n = dt.shape[1]
    out = np.empty((k, n, 3))
    for i in range(k):
        mag = math.sqrt(w[i, 0] ** 2 + w[i, 1] ** 2 + w[i, 2] ** 2)
        if mag > 0:
            ax, ay, az = w[i, 0] / mag, w[i, 1] / mag, w[i, 2] / mag
        else:
            ax, ay, az = 0.0, 0.0, 1.0
        vx, vy, vz = v[i, 0], v[i, 1], v[i, 2]
        cx, cy, cz = ay * vz - az * vy, az * vx - ax * vz, ax * vy - ay * vx   # a x v
        d = ax * vx + ay * vy + az * vz
        for j in range(n):
            th = -mag * dt[i, j]
            c, s = math.cos(th), math.sin(th)
            out[i, j, 0] = vx * c + cx * s + ax * d * (1.0 - c)
            out[i, j, 1] = vy * c + cy * s + ay * d * (1.0 - c)
            out[i, j, 2] = vz * c + cz * s + az * d * (1.0 - c)
    return out


class _Star:
    """One trail's state: mid-exposure position, flux, its exposure window and samples."""

    __slots__ = ("x", "y", "flux", "t_first", "dur", "t_ref", "times", "weights", "dx", "dy",
                 "box", "length", "ok", "snr", "along")


def _window(camera, blur, x, y):
    """(t_first, duration) of the star's exposure window (its rows' for a rolling shutter)."""
    if blur.line_time_s > 0:
        return blur.window_at(float(x), float(y))
    return 0.0, float(blur.exposure_s)


def _samples(camera, blur, st: _Star, omega, psf_sigma_px):
    """Time samples and weights over the star's window (rolling: with a margin, gated)."""
    T = float(blur.exposure_s)
    st.t_first, st.dur = _window(camera, blur, st.x, st.y)
    st.t_ref = st.t_first + 0.5 * st.dur
    lo, hi = st.t_first, st.t_first + st.dur
    if blur.line_time_s > 0:
        m = ROLLING_MARGIN_ROWS * blur.line_time_s * max(psf_sigma_px, 1.0)
        span = blur.line_time_s * (blur.height_px - 1) + T
        lo, hi = max(lo - m, 0.0), min(hi + m, span)
    ends = np.array([st.t_first, st.t_ref, st.t_first + st.dur])
    # one track call for the window's ends and the samples, guessing the star's previous
    # number of samples (the usual case); redrawn when its length asks for another
    prev = getattr(st, "times", None)
    n0 = prev.size if prev is not None else 0
    times = lo + (np.arange(n0) + 0.5) / max(n0, 1) * (hi - lo)
    x, y = trail_track(camera, st.x, st.y, st.t_ref, omega, np.concatenate([ends, times]))
    st.length = float(math.hypot(x[0, 1] - x[0, 0], y[0, 1] - y[0, 0])
                      + math.hypot(x[0, 2] - x[0, 1], y[0, 2] - y[0, 1]))
    if not math.isfinite(st.length):
        st.length = 0.0
    n = max(2, math.ceil(1.02 * st.length * (hi - lo) / max(st.dur, 1e-300)
                         / (TIME_STEP_SIGMA * psf_sigma_px)))
    st.weights = np.full(n, (hi - lo) / n / T)
    st.box = None  # the track's extent (_extent) is redrawn with it
    if n == n0:
        st.times = times
        st.dx, st.dy = x[0, 3:] - st.x, y[0, 3:] - st.y
        return
    st.times = lo + (np.arange(n) + 0.5) / n * (hi - lo)
    x, y = trail_track(camera, st.x, st.y, st.t_ref, omega, st.times)
    st.dx, st.dy = x[0] - st.x, y[0] - st.y


def _star_box(camera, blur, x_px, y_px, shape, ring_px=0.0):
    """(the star's state, its fit box grown by ``ring_px``, clipped to ``shape``)."""
    psf = float(camera.psf_sigma_px)
    st = _Star()
    st.x, st.y, st.flux, st.ok = float(x_px), float(y_px), 1.0, True
    _samples(camera, blur, st, np.asarray(blur.omega_rad_s, float), psf)
    y0, y1, x0, x1 = _box(st, psf, shape, 0.0)
    if ring_px > 0:
        r = math.ceil(ring_px)
        y0, y1 = max(y0 - r, 0), min(y1 + r, shape[0] - 1)
        x0, x1 = max(x0 - r, 0), min(x1 + r, shape[1] - 1)
    return st, (y0, y1, x0, x1)


def trail_box(camera, blur, x_px: float, y_px: float, shape) -> tuple[int, int, int, int]:
    """The fit's box of a star's trail (:func:`unit_trail_box`'s, without drawing it).

    Parameters
    ----------
    camera : starbench.scenes.Camera
    blur : MotionBlur
    x_px, y_px : float
        The star's mid-exposure position (px).
    shape : tuple of int
        The frame's (H, W).

    Returns
    -------
    tuple of int
        (y0, y1, x0, x1), inclusive.
    """
    return _star_box(camera, blur, x_px, y_px, shape)[1]


def unit_trail_box(camera, blur, x_px: float, y_px: float, shape, ring_px: float = 0.0):
    """The unit-flux trail model of a star at (``x_px``, ``y_px``) (its mid-exposure
    position) on the fit's box around its track, the box grown by ``ring_px``.

    Parameters
    ----------
    camera : starbench.scenes.Camera
        Projection, distortion, ``psf_sigma_px``.
    blur : MotionBlur
        The rate (``omega_rad_s``), the exposure and the read-out.
    x_px, y_px : float
        The star's mid-exposure position (px).
    shape : tuple of int
        The frame's (H, W): the box is clipped to it.
    ring_px : float
        Extra px on every side of the box (0: the fit's box, the track grown by the PSF's
        reach).

    Returns
    -------
    box : tuple of int
        (y0, y1, x0, x1), inclusive.
    g : ndarray (y1 - y0 + 1, x1 - x0 + 1)
        The model (sums to the star's light in the box, 1 for a trail wholly inside).
    """
    psf = float(camera.psf_sigma_px)
    st, (y0, y1, x0, x1) = _star_box(camera, blur, x_px, y_px, shape, ring_px)
    gt, dt, u0, inv = _profile_table(psf)
    reach = WINDOW_SIGMAS * psf + 1.0
    h, w = y1 - y0 + 1, x1 - x0 + 1
    gate = (None if blur.line_time_s <= 0 else
            np.ascontiguousarray(_gate(blur, np.arange(y0, y1 + 1), st.times), np.float64))
    g, _, _ = _shift_kernel(st.x + st.dx, st.y + st.dy, st.weights,
                            _NO_GATE if gate is None else gate, gate is not None, y0, x0, h,
                            w, reach, gt, dt, u0, inv, False)
    return (y0, y1, x0, x1), g


@numba.njit(cache=True, nogil=True)
def _add_track(out, xs, ys, wts, scale, x0, y0, reach, tab_g, tab_d, tab_u0,
               tab_inv):  # pragma: no cover
    """Add ``scale`` times the unit trail of the track ``xs, ys`` (samples of weight
    ``wts``, frame px) to ``out``, whose pixel (0, 0) is the frame's (y0, x0), each sample
    touching the pixels within ``reach``."""
    h, w = out.shape
    m = int(math.ceil(reach))
    gx = np.empty(2 * m + 2)
    dx = np.empty(2 * m + 2)
    gy = np.empty(2 * m + 2)
    dy = np.empty(2 * m + 2)
    for t in range(xs.shape[0]):
        x = xs[t] - x0
        y = ys[t] - y0
        c0, c1, r0, r1 = _sample_box(x, y, h, w, reach, m)
        if c1 < c0 or r1 < r0:
            continue
        _profile_run(x, c0, c1, tab_g, tab_d, tab_u0, tab_inv, gx, dx)
        _profile_run(y, r0, r1, tab_g, tab_d, tab_u0, tab_inv, gy, dy)
        a = scale * wts[t]
        for r in range(r0, r1 + 1):
            b = a * gy[r - r0]
            for c in range(c1 - c0 + 1):
                out[r, c0 + c] += b * gx[c]


@numba.njit(cache=True, nogil=True)
def _add_tracks(out, xs, ys, wts, flux, reach, tab_g, tab_d, tab_u0, tab_inv):  # pragma: no cover
    """Add ``flux[k]`` times the unit trail of each track ``xs[k], ys[k]`` (samples of
    weight ``wts``) to ``out`` (H, W), each sample touching the pixels within ``reach``."""
    for k in range(xs.shape[0]):
        _add_track(out, xs[k], ys[k], wts, flux[k], 0.0, 0.0, reach, tab_g, tab_d, tab_u0,
                   tab_inv)


def add_trail_models(out, camera, blur, x_px, y_px, flux, scale: float = 1.0,
                     step_sigma: float = TIME_STEP_SIGMA) -> np.ndarray:
    """Add ``scale`` times the trails of stars at mid-exposure (``x_px``, ``y_px``) of
    signal ``flux`` (DN) to ``out`` in place: the fit's model (:func:`unit_trail_box`),
    drawn for all of them at once on a global shutter (one batch of tracks, every star
    sampled as finely as the longest needs).

    Parameters
    ----------
    out : ndarray, float64 (H, W)
        The image to add to (changed in place).
    camera : starbench.scenes.Camera
        Projection, distortion, ``psf_sigma_px``.
    blur : MotionBlur
        The rate and the exposure; a rolling shutter (``line_time_s`` > 0) is drawn star by
        star (:func:`unit_trail_box`).
    x_px, y_px, flux : array_like (k,)
        Positions (px) and signals (DN); non-finite or non-positive ones are left out.
    scale : float
        The factor (-1: the models taken out).
    step_sigma : float
        The time samples' step along the track, PSF sigmas (:data:`TIME_STEP_SIGMA`: a
        relative ripple of 5e-9; 2: 1.4 %, for light known only roughly).

    Returns
    -------
    ndarray
        ``out``.
    """
    x = np.asarray(x_px, float).ravel()
    y = np.asarray(y_px, float).ravel()
    f = np.asarray(flux, float).ravel()
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(f) & (f > 0)
    x, y, f = x[ok], y[ok], f[ok] * float(scale)
    if x.size == 0:
        return out
    if blur.line_time_s > 0:
        for xi, yi, fi in zip(x, y, f, strict=True):
            (y0, y1, x0, x1), g = unit_trail_box(camera, blur, xi, yi, out.shape)
            out[y0:y1 + 1, x0:x1 + 1] += fi * g
        return out
    psf = float(camera.psf_sigma_px)
    xs, ys = _batch_tracks(camera, blur, x, y, step_sigma)
    n = xs.shape[1]
    gt, dt, u0, inv = _profile_table(psf)
    _add_tracks(out, xs, ys, np.full(n, 1.0 / n), np.ascontiguousarray(f),
                WINDOW_SIGMAS * psf + 1.0, gt, dt, u0, inv)
    return out


def _batch_tracks(camera, blur, x, y, step_sigma: float = TIME_STEP_SIGMA):
    """(xs, ys) (k, n): the global-shutter tracks of stars at mid-exposure (x, y), every
    one sampled as finely as the longest needs (``step_sigma`` PSF sigmas apart)."""
    psf = float(camera.psf_sigma_px)
    T = float(blur.exposure_s)
    omega = np.asarray(blur.omega_rad_s, float)
    ex, ey = trail_track(camera, x, y, 0.5 * T, omega, np.array([0.0, 0.5 * T, T]))
    length = np.hypot(ex[:, 1] - ex[:, 0], ey[:, 1] - ey[:, 0]) + np.hypot(
        ex[:, 2] - ex[:, 1], ey[:, 2] - ey[:, 1])
    lmax = float(np.nanmax(np.where(np.isfinite(length), length, 0.0)))
    n = max(2, math.ceil(1.02 * lmax / (float(step_sigma) * psf)))
    times = (np.arange(n) + 0.5) / n * T
    xs, ys = trail_track(camera, x, y, 0.5 * T, omega, times)
    return np.ascontiguousarray(xs, np.float64), np.ascontiguousarray(ys, np.float64)


def _global_positions(name: str, blur, x_px, y_px):
    """(x, y) float arrays of positions for a batch function drawing global-shutter trails
    only; ValueError naming ``name`` on a rolling shutter."""
    if blur.line_time_s > 0:
        msg = (f"{name} draws global-shutter trails only, got line_time_s = "
               f"{blur.line_time_s} s")
        raise ValueError(msg)
    return np.asarray(x_px, float).ravel(), np.asarray(y_px, float).ravel()


def trail_boxes(camera, blur, x_px, y_px, shape, ring_px: float = 0.0) -> np.ndarray:
    """The boxes of many stars' trails at once (a global shutter): each track's extent (at
    :data:`BOX_SAMPLES` instants) grown by the fit's PSF reach, a px, and ``ring_px``,
    clipped to the frame: :func:`trail_box`'s box, or a px or two larger.

    Parameters
    ----------
    camera : starbench.scenes.Camera
    blur : MotionBlur
        A global shutter's.
    x_px, y_px : array_like (n,)
        Mid-exposure positions (px).
    shape : tuple of int
        The frame's (H, W).
    ring_px : float
        Extra px on every side.

    Returns
    -------
    ndarray of int (n, 4)
        (y0, y1, x0, x1) inclusive; a non-finite track's is (0, -1, 0, -1) (empty).

    Raises
    ------
    ValueError
        A rolling shutter.
    """
    x, y = _global_positions("trail_boxes", blur, x_px, y_px)
    out = np.tile(np.array([0, -1, 0, -1]), (x.size, 1))
    if x.size == 0:
        return out
    # the track's extent from BOX_SAMPLES instants (an arc's sagitta between them is below
    # 0.05 px on the star1000 up to 20 deg/s: a px of slack covers it)
    T = float(blur.exposure_s)
    xs, ys = trail_track(camera, x, y, 0.5 * T, np.asarray(blur.omega_rad_s, float),
                         np.linspace(0.0, T, BOX_SAMPLES))
    r = WINDOW_SIGMAS * float(camera.psf_sigma_px) + 2.0
    ring = math.ceil(ring_px)
    with np.errstate(invalid="ignore"):
        lo_x, hi_x = xs.min(axis=1), xs.max(axis=1)
        lo_y, hi_y = ys.min(axis=1), ys.max(axis=1)
    fin = np.isfinite(lo_x) & np.isfinite(hi_x) & np.isfinite(lo_y) & np.isfinite(hi_y)
    h, w = shape
    out[fin, 0] = np.maximum(np.floor(lo_y[fin] - r) - ring, 0)
    out[fin, 1] = np.minimum(np.ceil(hi_y[fin] + r) + ring, h - 1)
    out[fin, 2] = np.maximum(np.floor(lo_x[fin] - r) - ring, 0)
    out[fin, 3] = np.minimum(np.ceil(hi_x[fin] + r) + ring, w - 1)
    return out


@numba.njit(cache=True, nogil=True)
def _template_sums(img, var, xs, ys, wts, reach, ring, tab_g, tab_d, tab_u0, tab_inv,
                   z, amp):  # pragma: no cover
    """For each track k: the unit trail on its box (the track grown by ``reach`` and
    ``ring`` px), and the matched filter of a trail of free amplitude and free constant
    background on ``img`` with weights ``1 / var``: ``z[k]`` the statistic, ``amp[k]`` the
    least-squares amplitude (:func:`forced_trail_z`); NaN where the box holds no weight."""
    hh, ww = img.shape
    for k in range(xs.shape[0]):
        z[k] = np.nan
        amp[k] = np.nan
        xlo, xhi = xs[k].min(), xs[k].max()
        ylo, yhi = ys[k].min(), ys[k].max()
        if not (np.isfinite(xlo) and np.isfinite(xhi) and np.isfinite(ylo)
                and np.isfinite(yhi)):
            continue
        y0 = max(int(math.floor(ylo - reach)) - ring, 0)
        y1 = min(int(math.ceil(yhi + reach)) + ring, hh - 1)
        x0 = max(int(math.floor(xlo - reach)) - ring, 0)
        x1 = min(int(math.ceil(xhi + reach)) + ring, ww - 1)
        if y1 < y0 or x1 < x0:
            continue
        h = y1 - y0 + 1
        w = x1 - x0 + 1
        g = np.zeros((h, w))
        _add_track(g, xs[k], ys[k], wts, 1.0, float(x0), float(y0), reach, tab_g, tab_d,
                   tab_u0, tab_inv)
        sw = 0.0
        swg = 0.0
        swgg = 0.0
        swd = 0.0
        swgd = 0.0
        for r in range(h):
            for c in range(w):
                wv = 1.0 / var[y0 + r, x0 + c]
                gv = g[r, c]
                d = img[y0 + r, x0 + c]
                sw += wv
                swg += wv * gv
                swgg += wv * gv * gv
                swd += wv * d
                swgd += wv * gv * d
        if not sw > 0:
            continue
        den = swgg - swg * swg / sw  # sum w g'^2, g' = g - sum w g / sum w
        if not den > 0:
            continue
        num = swgd - swg * swd / sw  # sum w g' d
        z[k] = num / math.sqrt(den)
        amp[k] = num / den


def forced_trail_z(image, var, camera, blur, x_px, y_px, ring_px: float = 0.0):
    """The matched filter of a trail of free flux and free constant background at each
    given mid-exposure position, all at once (a global shutter): ``z = sum w g' d /
    sqrt(sum w g'^2)``, ``g' = g - sum w g / sum w``, ``w = 1 / var``, over the trail's
    box (its track grown by the fit's PSF reach and ``ring_px``), ``g`` the unit trail of
    :func:`add_trail_models` (every star sampled as finely as the longest needs).

    Parameters
    ----------
    image : ndarray (H, W)
        The data (DN).
    var : ndarray (H, W)
        Pixel variances (DN^2; ``inf``: no weight).
    camera : starbench.scenes.Camera
    blur : MotionBlur
        A global shutter's (``line_time_s`` 0).
    x_px, y_px : array_like (n,)
        Mid-exposure positions (px).
    ring_px : float
        Extra px on every side of each box.

    Returns
    -------
    z : ndarray (n,)
        The statistic (sigma; N(0, 1) where no trail is, Gaussian pixels of variance
        ``var``); NaN where a box holds no weighted pixel.
    flux : ndarray (n,)
        The least-squares flux (DN).

    Raises
    ------
    ValueError
        A rolling shutter.
    """
    x, y = _global_positions("forced_trail_z", blur, x_px, y_px)
    z = np.full(x.size, np.nan)
    amp = np.full(x.size, np.nan)
    if x.size == 0:
        return z, amp
    psf = float(camera.psf_sigma_px)
    xs, ys = _batch_tracks(camera, blur, x, y)
    n = xs.shape[1]
    gt, dt, u0, inv = _profile_table(psf)
    _template_sums(np.ascontiguousarray(image, np.float64),
                   np.ascontiguousarray(var, np.float64), xs, ys, np.full(n, 1.0 / n),
                   WINDOW_SIGMAS * psf + 1.0, int(math.ceil(ring_px)), gt, dt, u0, inv, z,
                   amp)
    return z, amp


def _box(st: _Star, psf_sigma_px, shape, margin_px=0.0):
    """(y0, y1, x0, x1) inclusive box of the track grown by the PSF reach, its ends
    prolonged along the track by ``margin_px``."""
    r = WINDOW_SIGMAS * psf_sigma_px + 1.0
    x_lo, x_hi, y_lo, y_hi, x_a, x_b, y_a, y_b = _extent(st)
    if margin_px > 0 and st.dx.size >= 2:
        d = np.array([x_b - x_a, y_b - y_a])
        nd = math.hypot(d[0], d[1])
        if nd > 0:
            d *= margin_px / nd
            x_lo, x_hi = min(x_lo, x_a - d[0], x_b + d[0]), max(x_hi, x_a - d[0], x_b + d[0])
            y_lo, y_hi = min(y_lo, y_a - d[1], y_b + d[1]), max(y_hi, y_a - d[1], y_b + d[1])
    h, w = shape
    return (max(math.floor(y_lo - r), 0), min(math.ceil(y_hi + r), h - 1),
            max(math.floor(x_lo - r), 0), min(math.ceil(x_hi + r), w - 1))


def _extent(st: _Star):
    """(x min, x max, y min, y max, x first, x last, y first, y last) of the star's track
    ``(x + dx, y + dy)``, px; kept on the star until its position moves or
    :func:`_samples` redraws it."""
    key = (st.x, st.y)
    box = getattr(st, "box", None)
    if box is None or box[0] != key:
        xs, ys = st.x + st.dx, st.y + st.dy
        box = (key, (float(xs.min()), float(xs.max()), float(ys.min()), float(ys.max()),
                     float(xs[0]), float(xs[-1]), float(ys[0]), float(ys[-1])))
        st.box = box
    return box[1]


def _gate(blur, rows, times):
    """(rows, samples) fraction of each time sample's interval ``[t - dt/2, t + dt/2]``
    (uniform samples) during which the row integrates (``[row_start, row_start + T]``), as
    the renderer gates its samples (``sim/_kernels.py`` ``row_gate``); None for a global
    shutter. A 0/1 gate at the sample instant puts up to half a sample interval of light on
    the wrong side of each row's opening: 0.07 px along (1.4 x the bound) for the brightest
    star of a star1000_rolling frame at 10 deg/s about x (tests/test_trail_fit.py)."""
    if blur.line_time_s <= 0:
        return None
    r0 = blur.row_start_s(rows)[:, None]
    T = float(blur.exposure_s)
    t = np.asarray(times, float)[None, :]
    half = 0.5 * (float(t[0, 1] - t[0, 0]) if t.size > 1 else T)
    lo = np.maximum(t - half, r0)
    hi = np.minimum(t + half, r0 + T)
    return np.clip(hi - lo, 0.0, None) / (2.0 * half)


def _union_box(boxes):
    b = np.asarray(boxes)
    return int(b[:, 0].min()), int(b[:, 1].max()), int(b[:, 2].min()), int(b[:, 3].max())


def _groups(boxes) -> list[list[int]]:
    """Indices of trails whose boxes overlap, transitively (connected components), each
    ascending, the components in the order of their first index (scipy's
    ``connected_components`` labels, which the tests check)."""
    b = np.asarray(boxes, np.int64).reshape(-1, 4)
    lab = _box_components(b)
    out: dict[int, list[int]] = {}
    for i, k in enumerate(lab.tolist()):
        out.setdefault(k, []).append(i)
    return list(out.values())


@numba.njit(cache=True, nogil=True)
def _box_components(b):  # pragma: no cover
    """Component label of each inclusive box (y0, y1, x0, x1) under overlap, transitively:
    labels 0, 1, ... in the order of each component's first box (a flood fill)."""
    n = b.shape[0]
    lab = np.full(n, -1, np.int64)
    stack = np.empty(n, np.int64)
    k = 0
    for s0 in range(n):
        if lab[s0] >= 0:
            continue
        lab[s0] = k
        top = 0
        stack[0] = s0
        top = 1
        while top > 0:
            top -= 1
            i = stack[top]
            for j in range(n):
                if lab[j] < 0 and (b[i, 0] <= b[j, 1] and b[j, 0] <= b[i, 1]
                                   and b[i, 2] <= b[j, 3] and b[j, 2] <= b[i, 3]):
                    lab[j] = k
                    stack[top] = j
                    top += 1
        k += 1
    return lab


class _Group:
    """A group's pixels: box, union mask, data and background variance."""

    def __init__(self, idx, stars, image, var_bg, psf_sigma_px, margin_px, blur):
        self.idx = idx
        boxes = [_box(stars[i], psf_sigma_px, image.shape, margin_px) for i in idx]
        y0, y1, x0, x1 = _union_box(boxes)
        self.rows = np.arange(y0, y1 + 1)
        self.cols = np.arange(x0, x1 + 1)
        mask = np.zeros((y1 - y0 + 1, x1 - x0 + 1), bool)
        for b in boxes:
            mask[b[0] - y0:b[1] - y0 + 1, b[2] - x0:b[3] - x0 + 1] = True
        self.mask = mask.ravel()
        self.full = bool(self.mask.all())
        self.gates = [None if blur.line_time_s <= 0 else
                      np.ascontiguousarray(_gate(blur, self.rows, stars[i].times), np.float64)
                      for i in idx]
        self.mask_box = mask
        self.data_box = np.ascontiguousarray(image[y0:y1 + 1, x0:x1 + 1], np.float64)
        self.var_box = np.ascontiguousarray(var_bg[y0:y1 + 1, x0:x1 + 1], np.float64)
        # one star's box (the usual group) is its own mask: the box's pixels as they are
        self.data = self.data_box.ravel() if self.full else self.data_box.ravel()[self.mask]
        self.var_bg = self.var_box.ravel() if self.full else self.var_box.ravel()[self.mask]
        self._background = None

    @property
    def background(self) -> float:
        """The group's background B: the median of its pixels until set."""
        if self._background is None:
            self._background = float(_median(self.data))
        return self._background

    @background.setter
    def background(self, value: float):
        self._background = float(value)


@numba.njit(cache=True, nogil=True)
def _median(a):  # pragma: no cover
    """``np.median`` of a 1-D array, compiled (numpy's value to the bit: the middle element,
    or the mean of the two; a few hundred calls a frame)."""
    return np.median(a)


def _models(group: _Group, stars, blur, psf_sigma_px, xy=None, with_d=True):
    """Unit-flux models (g (m,), dg (2, m)) of the group's stars, each at ``xy`` (its
    current position by default) with its held track shape, on the group's pixels
    (``with_d`` False: (g, None))."""
    out = []
    gt, dt, u0, inv = _profile_table(psf_sigma_px)
    reach = WINDOW_SIGMAS * float(psf_sigma_px) + 1.0
    h, w = group.rows.size, group.cols.size
    for k, i in enumerate(group.idx):
        st = stars[i]
        x, y = (st.x, st.y) if xy is None else xy[k]
        gate = group.gates[k]
        g, gdx, gdy = _shift_kernel(x + st.dx, y + st.dy, st.weights,
                                    _NO_GATE if gate is None else gate, gate is not None,
                                    int(group.rows[0]), int(group.cols[0]), h, w, reach, gt,
                                    dt, u0, inv, with_d)
        m = group.mask
        if not with_d:
            out.append((g.ravel() if group.full else g.ravel()[m], None))
        elif group.full:
            out.append((g.ravel(), np.stack([gdx.ravel(), gdy.ravel()])))
        else:
            out.append((g.ravel()[m], np.stack([gdx.ravel()[m], gdy.ravel()[m]])))
    return out


_NO_GATE = np.zeros((1, 1))


def _sd(group, models, fluxes, noise):
    """Pixel sigmas: the background's variance plus, with ``noise`` = (gain, prnu), the
    star's shot noise ``s / gain`` and its gain non-uniformity ``(prnu s)^2``."""
    var = group.var_bg.copy()
    gain, prnu = noise
    if gain or prnu:
        s = np.maximum(sum(f * g for (g, _), f in zip(models, fluxes, strict=True)), 0.0)
        if gain:
            var += s / gain
        if prnu:
            var += (prnu * s) ** 2
    return np.sqrt(np.maximum(var, 1e-12))


@numba.njit(cache=True, nogil=True)
def _pixel_sd(var_bg, light, gain, prnu):  # pragma: no cover
    """:func:`_sd` of one pixel, compiled: the background's variance ``var_bg`` plus, for
    the stars' light there (clipped at 0), its shot noise ``light / gain`` (``gain`` > 0)
    and ``(prnu light)^2``; the sigma, at least 1e-6."""
    v = var_bg
    if gain > 0 or prnu > 0:
        s = max(light, 0.0)
        if gain > 0:
            v += s / gain
        if prnu > 0:
            v += (prnu * s) * (prnu * s)
    return math.sqrt(max(v, 1e-12))


@numba.njit(cache=True, nogil=True)
def _group_models(q, dxs, dys, wts, off, gates, gated, row0, col0, h, w, reach, tab_g, tab_d,
                  tab_u0, tab_inv, mode):  # pragma: no cover
    """The unit-flux models of a group's k stars at the parameters ``q`` (x_j, y_j, F_j ...,
    B), each track shape held (``dxs``, ``dys``, ``wts`` of star j at ``off[j]:off[j+1]``;
    ``gates`` (h, sum n_j) as :func:`_shift_kernel`'s): (k, 3, h, w) of g, dg/dx, dg/dy
    (``mode`` 1); (k, 1, h, w) of g alone (mode 0: a trial step's cost); (k, 3, h, w) with
    the derivatives alone, g left zero (mode 2: those of an accepted trial)."""
    k = off.size - 1
    out = np.zeros((k, 1 if mode == 0 else 3, h, w))
    with_g = mode != 2
    with_d = mode != 0
    m = int(math.ceil(reach))
    gx = np.empty(2 * m + 2)
    dx = np.empty(2 * m + 2)
    gy = np.empty(2 * m + 2)
    dy = np.empty(2 * m + 2)
    for j in range(k):
        xj = q[3 * j] - col0
        yj = q[3 * j + 1] - row0
        # 2-D planes and unit-stride runs: the loops below compile to vector code
        g0 = out[j, 0]
        g1 = out[j, 1] if with_d else out[j, 0]
        g2 = out[j, 2] if with_d else out[j, 0]
        for t in range(off[j], off[j + 1]):
            x = xj + dxs[t]
            y = yj + dys[t]
            c0, c1, r0, r1 = _sample_box(x, y, h, w, reach, m)
            if c1 < c0 or r1 < r0:
                continue
            _profile_run(x, c0, c1, tab_g, tab_d, tab_u0, tab_inv, gx, dx)
            _profile_run(y, r0, r1, tab_g, tab_d, tab_u0, tab_inv, gy, dy)
            wt = wts[t]
            nc = c1 - c0 + 1
            for r in range(r0, r1 + 1):
                gf = gates[r, t] if gated else 1.0
                if gf == 0.0:
                    continue
                a = wt * gf * gy[r - r0]
                if with_g:
                    for c in range(nc):
                        g0[r, c0 + c] += a * gx[c]
                if with_d:
                    b = wt * gf * dy[r - r0]
                    for c in range(nc):
                        g1[r, c0 + c] += a * dx[c]
                    for c in range(nc):
                        g2[r, c0 + c] += b * gx[c]
    return out


@numba.njit(cache=True, nogil=True)
def _group_residual(models, q, data, isd):  # pragma: no cover
    """The whitened residual ``r = (data - mu) isd`` (h w,) of the model ``mu = sum_j F_j g_j
    + B`` (``models[:, 0]`` the g_j; ``isd`` the pixels' inverse sigma, 0 outside the group's
    mask) at the parameters ``q`` = (x_j, y_j, F_j ..., B)."""
    k = models.shape[0]
    npx = data.size
    md = models.reshape(k, models.shape[1], npx)
    dd = data.reshape(npx)
    sd = isd.reshape(npx)
    res = np.empty(npx)
    bkg = q[3 * k]
    for i in range(npx):
        mu = bkg
        for j in range(k):
            mu += q[3 * j + 2] * md[j, 0, i]
        res[i] = (dd[i] - mu) * sd[i]
    return res


@numba.njit(cache=True, nogil=True)
def _group_cost(models, q, data, isd):  # pragma: no cover
    """chi^2 of :func:`_group_residual`."""
    res = _group_residual(models, q, data, isd)
    return float(res @ res)


@numba.njit(cache=True, nogil=True)
def _group_normal(models, q, data, isd):  # pragma: no cover
    """chi^2, the Gauss-Newton matrix ``J^T J`` and ``J^T r`` of :func:`_group_residual`
    over the parameters (x_j, y_j, F_j ..., B): the normal equations of :func:`_fit_group`,
    the whitened Jacobian (3k + 1, h w) built in one pass and multiplied by BLAS."""
    k = models.shape[0]
    if k == 1:
        return _single_normal(models, q, data, isd)
    npx = data.size
    p = 3 * k + 1
    md = models.reshape(k, 3, npx)
    sd = isd.reshape(npx)
    res = _group_residual(models, q, data, isd)
    jm = np.empty((p, npx))
    for j in range(k):
        f = q[3 * j + 2]
        for i in range(npx):
            s = sd[i]
            jm[3 * j, i] = f * s * md[j, 1, i]
            jm[3 * j + 1, i] = f * s * md[j, 2, i]
            jm[3 * j + 2, i] = s * md[j, 0, i]
    jm[p - 1] = sd
    return float(res @ res), jm @ jm.T, jm @ res


@numba.njit(cache=True, nogil=True)
def _single_normal(models, q, data, isd):  # pragma: no cover
    """:func:`_group_normal` of a lone star (x, y, F, B): the ten sums of ``J^T J`` and the
    four of ``J^T r`` in scalar accumulators, one pass over the pixels."""
    npx = data.size
    md = models.reshape(3, npx)
    dd = data.reshape(npx)
    sd = isd.reshape(npx)
    f, bkg = q[2], q[3]
    cost = 0.0
    axx = axy = axf = axb = ayy = ayf = ayb = aff = afb = abb = 0.0
    gx = gy = gf = gb = 0.0
    for i in range(npx):
        s = sd[i]
        if s == 0.0:
            continue
        g = md[0, i]
        res = (dd[i] - (bkg + f * g)) * s
        jx = f * s * md[1, i]
        jy = f * s * md[2, i]
        jf = s * g
        cost += res * res
        axx += jx * jx
        axy += jx * jy
        axf += jx * jf
        axb += jx * s
        ayy += jy * jy
        ayf += jy * jf
        ayb += jy * s
        aff += jf * jf
        afb += jf * s
        abb += s * s
        gx += jx * res
        gy += jy * res
        gf += jf * res
        gb += s * res
    a = np.array([[axx, axy, axf, axb], [axy, ayy, ayf, ayb], [axf, ayf, aff, afb],
                  [axb, ayb, afb, abb]])
    return cost, a, np.array([gx, gy, gf, gb])


class _GroupTracks:
    """The held track shapes of a group's stars, concatenated for :func:`_group_models`."""

    def __init__(self, group: _Group, stars, psf_sigma_px):
        sts = [stars[i] for i in group.idx]
        self.dxs = np.ascontiguousarray(np.concatenate([st.dx for st in sts]), np.float64)
        self.dys = np.ascontiguousarray(np.concatenate([st.dy for st in sts]), np.float64)
        self.wts = np.ascontiguousarray(np.concatenate([st.weights for st in sts]),
                                        np.float64)
        self.off = np.concatenate([[0], np.cumsum([st.dx.size for st in sts])]).astype(
            np.int64)
        self.gated = group.gates[0] is not None
        self.gates = (np.ascontiguousarray(np.concatenate(group.gates, axis=1), np.float64)
                      if self.gated else _NO_GATE)
        self.row0, self.col0 = int(group.rows[0]), int(group.cols[0])
        self.h, self.w = group.rows.size, group.cols.size
        self.reach = WINDOW_SIGMAS * float(psf_sigma_px) + 1.0
        self.tables = _profile_table(psf_sigma_px)

    def models(self, q, mode=1):
        """(k, 3, h, w): each star's g, dg/dx, dg/dy at ``q`` (:func:`_group_models`'
        ``mode``)."""
        gt, dt, u0, inv = self.tables
        return _group_models(q, self.dxs, self.dys, self.wts, self.off, self.gates,
                             self.gated, self.row0, self.col0, self.h, self.w, self.reach,
                             gt, dt, u0, inv, mode)


def _fit_group(group: _Group, stars, blur, psf_sigma_px, gain):
    """Maximum likelihood of the group's (x_i, y_i, F_i ..., B), tracks held (module notes):
    Levenberg-Marquardt on the normal equations (Marquardt's diagonal scaling), the pixel
    variances those of the pass's starting point; returns (params, converged, J^T J at
    the params). The model and the normal equations come from :func:`_group_models` and
    :func:`_group_normal` on the group's box (its mask as zero weights)."""
    k = len(group.idx)
    q = np.empty(3 * k + 1)
    for j, i in enumerate(group.idx):
        q[3 * j:3 * j + 3] = stars[i].x, stars[i].y, stars[i].flux
    q[-1] = group.background
    tracks = _GroupTracks(group, stars, psf_sigma_px)
    models = tracks.models(q)
    # the pixel variances at the pass's start (the previous pass's estimate): fixed within
    # the pass, so that each pass is one weighted least squares (:func:`_sd`)
    var = group.var_box.copy()
    gn, prnu = gain
    if gn or prnu:
        sig = np.maximum(np.tensordot(q[2:-1:3], models[:, 0], axes=1), 0.0)
        if gn:
            var += sig / gn
        if prnu:
            var += (prnu * sig) ** 2
    isd = 1.0 / np.sqrt(np.maximum(var, 1e-12))
    if not group.full:
        isd = np.where(group.mask_box, isd, 0.0)
    gt, dt, u0, inv = tracks.tables
    q, done, a = _lm_fit(q, tracks.dxs, tracks.dys, tracks.wts, tracks.off, tracks.gates,
                         tracks.gated, tracks.row0, tracks.col0, tracks.h, tracks.w,
                         tracks.reach, gt, dt, u0, inv, models, group.data_box, isd,
                         MAX_ITERATIONS, MAX_EVALUATIONS, POSITION_TOL_PX, CHI2_TOL,
                         LM_LAMBDA_REFUSED)
    return q, bool(done), a


def _fit_lone(st: _Star, img, var_bg, psf_sigma_px, gain, margin_px):
    """:func:`_fit_group` of one star of a global shutter on its box (:func:`_box`) in one
    compiled call (:func:`_lone_kernel`): returns (params, converged, J^T J, the box's
    least pixel variance)."""
    y0, y1, x0, x1 = _box(st, psf_sigma_px, img.shape, margin_px)
    gt, dt, u0, inv = _profile_table(psf_sigma_px)
    gn, prnu = gain
    return _lone_kernel(float(st.x), float(st.y), float(st.flux),
                        np.ascontiguousarray(st.dx, np.float64),
                        np.ascontiguousarray(st.dy, np.float64),
                        np.ascontiguousarray(st.weights, np.float64), img, var_bg, y0, y1,
                        x0, x1, WINDOW_SIGMAS * float(psf_sigma_px) + 1.0, gt, dt, u0, inv,
                        float(gn or 0.0), float(prnu), MAX_ITERATIONS, MAX_EVALUATIONS,
                        POSITION_TOL_PX, CHI2_TOL, LM_LAMBDA_REFUSED)


@numba.njit(cache=True, nogil=True)
def _lone_kernel(x, y, flux, dxs, dys, wts, img, var_bg, y0, y1, x0, x1, reach, tab_g, tab_d,
                 tab_u0, tab_inv, gain, prnu, max_iterations, max_evaluations,
                 position_tol_px, chi2_tol, lambda_refused):  # pragma: no cover
    """:func:`_fit_lone`: the box's data and variances (float64), its median as the start's
    background (:class:`_Group`), the start's model and pixel sigmas (:func:`_fit_group`)
    and :func:`_lm_fit`, numpy's operations in numpy's order."""
    h, w = y1 - y0 + 1, x1 - x0 + 1
    data = np.empty((h, w))
    var = np.empty((h, w))
    for r in range(h):
        for c in range(w):
            data[r, c] = img[y0 + r, x0 + c]
            var[r, c] = var_bg[y0 + r, x0 + c]
    q = np.empty(4)
    q[0], q[1], q[2] = x, y, flux
    q[3] = np.median(data)
    off = np.array([0, dxs.size], np.int64)
    gates = np.zeros((1, 1))
    models = _group_models(q, dxs, dys, wts, off, gates, False, y0, x0, h, w, reach, tab_g,
                           tab_d, tab_u0, tab_inv, 1)
    var_min = var.min()
    isd = np.empty((h, w))
    for r in range(h):
        for c in range(w):
            isd[r, c] = 1.0 / _pixel_sd(var[r, c], q[2] * models[0, 0, r, c], gain, prnu)
    q, done, a = _lm_fit(q, dxs, dys, wts, off, gates, False, y0, x0, h, w, reach, tab_g,
                         tab_d, tab_u0, tab_inv, models, data, isd, max_iterations,
                         max_evaluations, position_tol_px, chi2_tol, lambda_refused)
    return q, done, a, var_min


@numba.njit(cache=True, nogil=True)
def _lm_fit(q, dxs, dys, wts, off, gates, gated, row0, col0, h, w, reach, tab_g, tab_d,
            tab_u0, tab_inv, models, data, isd, max_iterations, max_evaluations,
            position_tol_px, chi2_tol, lambda_refused):  # pragma: no cover
    """The Levenberg-Marquardt iterations of :func:`_fit_group` from ``q`` (its models
    ``models`` at q): Marquardt's diagonal scaling, lambda from 1e-3, divided by 3 on a step
    taken (at least 1e-4), times 10 on one refused (at least ``lambda_refused``,
    :data:`LM_LAMBDA_REFUSED`); converged when a step is below the tolerances (every
    position step < ``position_tol_px`` and every relative flux step < 1e-5) or would
    lower chi^2 by less than ``chi2_tol`` (a fraction ~ sqrt(chi2_tol) of any parameter's
    sigma), or when no step lowers the cost (a minimum to round-off). A trial's cost
    comes from its model alone (:func:`_group_models` mode 0), its derivatives only for a
    step taken and not the last (the converging step moves the parameters by a fraction of
    their sigma: J^T J is kept from before it). Returns (params, converged, J^T J)."""
    k = off.size - 1
    p = 3 * k + 1
    cost, a, gv = _group_normal(models, q, data, isd)
    lam = 1e-3
    done = False
    evals = 0
    small = False
    for _ in range(max_iterations):
        if evals >= max_evaluations:
            break
        dia = np.empty(p)
        for u in range(p):
            dia[u] = max(a[u, u], 1e-30)
        taken = False
        for _ in range(8):
            mat = a.copy()
            for u in range(p):
                mat[u, u] += lam * dia[u]
            try:
                d = np.linalg.solve(mat, gv)
            except Exception:  # singular to machine precision
                lam *= 10.0
                continue
            pos = 0.0
            fl = 0.0
            for j in range(k):
                pos = max(pos, abs(d[3 * j]), abs(d[3 * j + 1]))
                fl = max(fl, abs(d[3 * j + 2] / max(abs(q[3 * j + 2]), 1e-3)))
            small = (pos < position_tol_px and fl < 1e-5) or float(d @ gv) < chi2_tol
            qn = q + d
            g_n = _group_models(qn, dxs, dys, wts, off, gates, gated, row0, col0, h, w,
                                reach, tab_g, tab_d, tab_u0, tab_inv, 0)
            cost_n = _group_cost(g_n, qn, data, isd)
            evals += 1
            if cost_n <= cost:
                q = qn
                if small:  # converged: this step's derivatives are not needed
                    taken = True
                    break
                models = _group_models(qn, dxs, dys, wts, off, gates, gated, row0, col0, h,
                                       w, reach, tab_g, tab_d, tab_u0, tab_inv, 2)
                models[:, 0] = g_n[:, 0]
                cost, a, gv = _group_normal(models, q, data, isd)
                lam = max(lam / 3.0, 1e-4)
                taken = True
                break
            if small:
                break
            lam = max(lam * 10.0, lambda_refused)
        if not taken and not small:  # no step lowers the cost: a minimum to round-off
            done = True
            break
        if small:
            done = True
            break
    return q, done, a


@numba.njit(cache=True, nogil=True)
def _scan_sums(xs, ys, data, var, reach, tab_g, tab_d, tab_u0, tab_inv, n_win,
               rho):  # pragma: no cover
    """:func:`_along_scan`'s profile ``z2`` (one per window of ``n_win`` consecutive points):
    per point (xs, ys) of a box's coordinates the pixel-integrated PSF's sums
    ``a = sum_x P(x - p) (d(x) - B) / var(x)`` and ``v = sum_x P(x - p) / var(x)`` over the
    box (``data`` d, ``var`` its variances: a pixel of infinite, non-positive or NaN
    variance or NaN data has no weight; B the median of every third weighted pixel), their
    window means ``C`` and ``N`` (running sums, as ``np.cumsum``) and ``C^2 / (N rho)`` where
    both are positive, else 0."""
    h, w = data.shape
    ivar = np.zeros((h, w))
    n = 0
    for r in range(h):
        for c in range(w):
            v = var[r, c]
            if v > 0 and v < np.inf and np.isfinite(data[r, c]):
                ivar[r, c] = 1.0 / v
                n += 1
    a = np.zeros(xs.size)
    s = np.zeros(xs.size)
    if n == 0:
        return _scan_windows(a, s, n_win, rho)
    sub = np.empty((n + 2) // 3)
    k = 0
    j = 0
    for r in range(h):
        for c in range(w):
            if ivar[r, c] > 0:
                if k % 3 == 0 and j < sub.size:
                    sub[j] = data[r, c]
                    j += 1
                k += 1
    bkg = np.median(sub[:j])
    res = np.zeros((h, w))
    for r in range(h):
        for c in range(w):
            if ivar[r, c] > 0:
                res[r, c] = (data[r, c] - bkg) * ivar[r, c]
    m = int(math.ceil(reach))
    gx = np.empty(2 * m + 2)
    dx = np.empty(2 * m + 2)
    gy = np.empty(2 * m + 2)
    dy = np.empty(2 * m + 2)
    for t in range(xs.size):
        c0, c1, r0, r1 = _sample_box(xs[t], ys[t], h, w, reach, m)
        if c1 < c0 or r1 < r0:
            continue
        _profile_run(xs[t], c0, c1, tab_g, tab_d, tab_u0, tab_inv, gx, dx)
        _profile_run(ys[t], r0, r1, tab_g, tab_d, tab_u0, tab_inv, gy, dy)
        sa = 0.0
        sv = 0.0
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                p = gy[r - r0] * gx[c - c0]
                sa += p * res[r, c]
                sv += p * ivar[r, c]
        a[t] = sa
        s[t] = sv
    return _scan_windows(a, s, n_win, rho)


@numba.njit(cache=True, nogil=True)
def _scan_windows(a, v, n_win, rho):  # pragma: no cover
    """:func:`_scan_sums`' ``z2`` from its per-point sums."""
    n = a.size
    ca = np.empty(n + 1)
    cv = np.empty(n + 1)
    ca[0] = 0.0
    cv[0] = 0.0
    for i in range(n):
        ca[i + 1] = ca[i] + a[i]
        cv[i + 1] = cv[i] + v[i]
    z2 = np.zeros(n + 1 - n_win)
    for k in range(n + 1 - n_win):
        c = (ca[k + n_win] - ca[k]) / n_win  # window k: points k .. k + n_win - 1
        nv = (cv[k + n_win] - cv[k]) / n_win
        if c > 0 and nv > 0:
            z2[k] = c * c / (nv * rho)
    return z2


def _along_scan(st: _Star, img, var_bg, psf, camera, blur, omega, others=()):
    """The best start along a lone trail: a 1-D scan of its mid-exposure instant.

    The fit's chi^2 along the trail is flat over its middle and informed by its two ends
    only; beyond the PSF's reach of the optimum it is a random walk with a drift of
    ~2 SNR^2 / L per px (the light of the ``|s|`` px of trail the model puts off the data at
    either end), whose local minima (several per trail at SNR 10-30 on 250 px trails) stop
    Levenberg-Marquardt (a start 20 px off along a 250 px trail at SNR 30 stays 12.6 px
    off). The scan moves the star's reference instant by tau in steps of
    :data:`SCAN_STEP_SIGMA` PSF sigmas of the track, to :data:`SCAN_REACH_LENGTH` of the
    trail either way: the star's track at ``t + tau`` over its window, the exact path the
    rate draws. With the unit trail ``g_tau = sum_t w P(x - p(t + tau))`` (P the
    pixel-integrated PSF) its correlation with the data less the background,
    ``C(tau) = sum_x g_tau (d - B) / var``, is the sum of the PSF-weighted data along the
    extended track over the window (one cumulative sum), and ``sum_x g_tau^2 / var`` is
    ``N(tau) rho``: N the same sum of the PSF-weighted inverse variance, rho the unit trail's
    ``sum g^2`` for unit variance (its autocorrelation along the track, ``1 / (L sqrt(2 pi)
    s)``, ``s^2 = 2 sigma^2 + 1/6``: two pixel-integrated Gaussians). The flux profiled
    out (F >= 0), chi^2 is ``-C^2 / (N rho)`` up to a constant. Returns the scan's best
    mid-exposure position, its chi^2 gain over the current one, the profile likelihood's
    second moment about the best (px^2, module notes "Covariance") and the trail's unit
    direction, or None (a rolling shutter, whose rows' windows move with the star; a trail
    shorter than :data:`SCAN_MIN_LENGTH_SIGMAS` PSF sigmas, within the optimum's basin).
    ``others``: the (star, flux) of a group's other members, their models subtracted."""
    if blur.line_time_s > 0 or not st.length >= SCAN_MIN_LENGTH_SIGMAS * psf or st.dur <= 0:
        return None
    step_px = SCAN_STEP_SIGMA * psf
    n_win = max(2, math.ceil(st.length / step_px))
    dt = st.dur / n_win
    k_max = math.ceil(SCAN_REACH_LENGTH * n_win)
    times = st.t_first + (np.arange(-k_max, n_win + k_max) + 0.5) * dt
    x, y = trail_track(camera, st.x, st.y, st.t_ref, omega, times)
    x, y = x[0], y[0]
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        return None
    reach = WINDOW_SIGMAS * psf + 1.0
    hgt, wid = img.shape
    y0, y1 = max(math.floor(y.min() - reach), 0), min(math.ceil(y.max() + reach), hgt - 1)
    x0, x1 = max(math.floor(x.min() - reach), 0), min(math.ceil(x.max() + reach), wid - 1)
    if y1 < y0 or x1 < x0:
        return None
    data = np.asarray(img[y0:y1 + 1, x0:x1 + 1], np.float64)
    for o, f_o in others:
        data = data - f_o * trail_model_shift(
            o.x + o.dx, o.y + o.dy, psf_sigma_px=psf, rows=np.arange(y0, y1 + 1),
            cols=np.arange(x0, x1 + 1), weights=o.weights)[0]
    gt, gd, u0, inv = _profile_table(psf)
    s_px = math.sqrt(2.0 * psf * psf + 1.0 / 6.0)
    rho = 1.0 / (max(st.length, step_px) * math.sqrt(2.0 * math.pi) * s_px)
    z2 = _scan_sums(x - x0, y - y0, np.ascontiguousarray(data),
                    np.ascontiguousarray(var_bg[y0:y1 + 1, x0:x1 + 1], np.float64), reach,
                    gt, gd, u0, inv, n_win, rho)
    kb = int(np.argmax(z2))
    gain = float(z2[kb] - z2[k_max])
    # the profile likelihood's second moment about its best, px^2 (module notes,
    # "Covariance"): exp(-chi^2 / 2) over the scan, the offsets at the track's mean speed
    lik = np.exp(-0.5 * (z2[kb] - z2))
    off_px = (np.arange(z2.size) - kb) * (st.length / n_win)
    # less the grid's own spread (Sheppard's correction, h^2 / 12)
    var_pl = float(np.sum(lik * off_px ** 2) / np.sum(lik)) - (st.length / n_win) ** 2 / 12
    # window kb's middle, t_ref + (kb - k_max) dt: sample index kb + n_win / 2 - 1/2
    ib = kb + 0.5 * n_win - 0.5
    idx = np.arange(x.size)
    d = np.array([x[-1] - x[0], y[-1] - y[0]])
    d /= max(float(np.hypot(d[0], d[1])), 1e-300)
    return float(np.interp(ib, idx, x)), float(np.interp(ib, idx, y)), gain, var_pl, d


def _fit_members(members, stars, img, var_bg, psf, gain, blur, camera, omega, init, bkg):
    """The passes of one group's fit (module notes), the stars' states updated; returns each
    member's flux over its sigma (-inf where the fit failed)."""
    snr = np.full(len(members), -np.inf)
    if len(members) == 1 and not hasattr(stars[members[0]], "along"):
        # a lone trail's start: the best along it (:func:`_along_scan`), once
        st = stars[members[0]]
        scan = _along_scan(st, img, var_bg, psf, camera, blur, omega)
        st.along = None if scan is None else scan[3:]
        if scan is not None and scan[2] > SCAN_MIN_GAIN and math.hypot(
                scan[0] - st.x, scan[1] - st.y) > SCAN_MIN_MOVE_SIGMAS * psf:
            st.x, st.y = scan[0], scan[1]
            _samples(camera, blur, st, omega, psf)
    for it in range(IRLS_PASSES):
        start = np.array([[stars[i].x, stars[i].y, stars[i].flux] for i in members])
        margin = max(INIT_MARGIN_PX, INIT_MARGIN_LENGTH * max(stars[i].length
                                                              for i in members))
        if len(members) == 1 and blur.line_time_s <= 0:  # the usual group: compiled
            p, done, a, var_min = _fit_lone(stars[members[0]], img, var_bg, psf, gain,
                                            margin if it == 0 else 0.0)
        else:
            grp = _Group(members, stars, img, var_bg, psf, margin if it == 0 else 0.0, blur)
            p, done, a = _fit_group(grp, stars, blur, psf, gain)
            var_min = float(np.min(grp.var_bg))
        try:
            var = np.diag(np.linalg.inv(a))
        except np.linalg.LinAlgError:
            var = np.full(a.shape[0], np.inf)
        for j, i in enumerate(members):
            st = stars[i]
            x, y, f = p[3 * j:3 * j + 3]
            bad = (not (np.isfinite(x) and np.isfinite(y) and np.isfinite(f)) or f <= 0
                   or math.hypot(x - init[i, 0], y - init[i, 1])
                   > (0.5 + INIT_MARGIN_LENGTH) * st.length + WINDOW_SIGMAS * psf
                   + INIT_MARGIN_PX)
            # the pass's flux over its sigma, a non-positive flux's too (no star there)
            st.snr = (float(f) / math.sqrt(var[3 * j + 2])
                      if np.isfinite(f) and 0 < var[3 * j + 2] < np.inf else -np.inf)
            if bad:
                st.ok = False
                st.x, st.y = init[i]
                snr[j] = -np.inf
                _samples(camera, blur, st, omega, psf)
                continue
            st.ok = bool(done)
            st.x, st.y, st.flux = float(x), float(y), float(f)
            snr[j] = f / math.sqrt(var[3 * j + 2]) if var[3 * j + 2] > 0 else -np.inf
            _samples(camera, blur, st, omega, psf)
        bkg[members] = p[-1]
        now = np.array([[stars[i].x, stars[i].y, stars[i].flux] for i in members])
        moved = np.hypot(now[:, 0] - start[:, 0], now[:, 1] - start[:, 1])
        # a move within the star's own position sigma redraws its track by a fraction of
        # that sigma (the track's shape changes by <= 0.035 px per px on the star1000)
        sd = np.sqrt(np.nan_to_num(var[0:3 * len(members):3] + var[1:3 * len(members):3],
                                   nan=0.0, posinf=0.0))
        if (np.isfinite(snr).all() and np.all(moved < np.maximum(REPASS_PX, REPASS_SIGMAS * sd))
                and _weights_kept(start[:, 2], now[:, 2], [stars[i].length for i in members],
                                  psf, gain, var_min)):
            break  # the weights and the track would not change: the next pass is this one
    return snr


def _weights_kept(f_old, f_new, lengths, psf, gain, var_px) -> bool:
    """Whether the flux changes ``f_old -> f_new`` move no star's peak pixel variance (its
    shot noise ``s / gain`` and ``(prnu s)^2``) by :data:`REPASS_VAR_FRAC` of ``var_px``: the
    peak ``s = F / (2 pi sigma^2 + sqrt(2 pi) sigma L)`` (a static Gaussian's peak, a long
    trail's across-profile peak spread over its length L)."""
    gn, prnu = gain
    if not (gn or prnu):
        return True
    peak = 1.0 / (2.0 * math.pi * psf * psf + math.sqrt(2.0 * math.pi) * psf
                  * np.maximum(np.asarray(lengths, float), 0.0))
    s0, s1 = np.asarray(f_old, float) * peak, np.asarray(f_new, float) * peak
    dv = np.zeros_like(s0)
    if gn:
        dv += np.abs(s1 - s0) / gn
    if prnu:
        dv += np.abs(s1 * s1 - s0 * s0) * prnu * prnu
    return bool(np.all(dv <= REPASS_VAR_FRAC * max(var_px, 1e-12)))


def _residual_snr(k, kept, stars, img, var_bg, psf, blur, background):
    """Matched-filter SNR of trail ``k`` (its track at its current position) on the frame
    minus the fitted models of the trails ``kept``, over k's own window: the least-squares
    amplitude ``sum g r / var / sum g^2 / var`` times ``sqrt(sum g^2 / var)``."""
    grp = _Group([k, *kept], stars, img, var_bg, psf, 0.0, blur)
    y0, y1, x0, x1 = _box(stars[k], psf, img.shape, 0.0)
    grp.rows, grp.cols = np.arange(y0, y1 + 1), np.arange(x0, x1 + 1)
    grp.data = img[y0:y1 + 1, x0:x1 + 1].astype(np.float64).ravel()
    var = var_bg[y0:y1 + 1, x0:x1 + 1].astype(np.float64).ravel()
    grp.mask = np.ones(grp.data.size, bool)
    grp.full = True
    grp.gates = [None if blur.line_time_s <= 0 else
                 np.ascontiguousarray(_gate(blur, grp.rows, stars[i].times), np.float64)
                 for i in grp.idx]
    models = _models(grp, stars, blur, psf, with_d=False)
    r = grp.data - background
    for (g, _), i in zip(models[1:], kept, strict=True):
        r -= stars[i].flux * g
    g = models[0][0]
    s = float(np.sum(g * g / var))
    if s <= 0:
        return -np.inf
    return float(np.sum(g * r / var)) / math.sqrt(s)


def _screen(members, snr_det, stars, img, var_bg, psf, gain, blur, camera, omega, init, bkg,
            prune_snr):
    """The members of a group worth a joint fit: the detector's brightest fitted alone, then
    each next one (by the detector's SNR) kept when its matched-filter SNR on the residual
    of those kept (:func:`_residual_snr`) reaches ``prune_snr``, the kept ones refitted
    alone or together as they grow. A second detection of one trail finds no light left."""
    order = sorted(members, key=lambda i: -snr_det[i])
    kept = [order[0]]
    _fit_members(kept, stars, img, var_bg, psf, gain, blur, camera, omega, init, bkg)
    for k in order[1:]:
        if _residual_snr(k, kept, stars, img, var_bg, psf, blur, float(bkg[kept[0]])) \
                >= prune_snr:
            kept.append(k)
    return kept



def _correlate_same(x, k):
    """The cross-correlations ``sum_u k[i](u) x[i](p + u)`` of each image ``x[i]`` (h, w)
    with its odd-sized kernel ``k[i]`` (kernel centred), on the image's own grid (zero
    outside it): ``scipy.signal.fftconvolve(x[i], k[i][::-1, ::-1], mode="same")``, both
    pairs through one batched real FFT of the padded size."""
    import scipy.fft as sfft

    h, w = x.shape[1:]
    kh, kw = k.shape[1:]
    sh = (sfft.next_fast_len(h + kh - 1, True), sfft.next_fast_len(w + kw - 1, True))
    spec = sfft.rfft2(x, s=sh, workers=1) * sfft.rfft2(k[:, ::-1, ::-1], s=sh, workers=1)
    full = sfft.irfft2(spec, s=sh, workers=1)
    hy, hx = (kh - 1) // 2, (kw - 1) // 2
    return full[:, hy:hy + h, hx:hx + w]


@numba.njit(cache=True, nogil=True)
def _near_track(ri, ci, h, w, radius):  # pragma: no cover
    """(h, w) True within ``radius`` px (Euclidean, pixel centres) of any pixel (ri, ci):
    ``scipy.ndimage.distance_transform_edt(~on) <= radius`` drawn only around the track."""
    out = np.zeros((h, w), np.bool_)
    m = int(math.floor(radius))
    for t in range(ri.size):
        for di in range(-m, m + 1):
            rr = ri[t] + di
            if rr < 0 or rr >= h:
                continue
            for dj in range(-m, m + 1):
                cc = ci[t] + dj
                if cc < 0 or cc >= w or out[rr, cc]:
                    continue
                if math.sqrt(float(di * di + dj * dj)) <= radius:
                    out[rr, cc] = True
    return out


def _residual_peaks(members, stars, img, var_bg, psf, gain, blur, background):
    """The strongest residual trail in a fitted group's box (module notes, "Residual
    trails"): the matched filter of the frame minus the group's model at the group's own
    rate, the template the brightest member's track shape; returns (snr, x, y, amplitude)
    of its peak (mid-exposure position, px; amplitude in DN)."""
    y0, y1, x0, x1 = _union_box([_box(stars[i], psf, img.shape, 0.0) for i in members])
    h, w = y1 - y0 + 1, x1 - x0 + 1
    gt, dt, u0, inv = _profile_table(psf)
    reach = WINDOW_SIGMAS * psf + 1.0
    model = np.zeros((h, w))
    for i in members:
        st = stars[i]
        gate = (_NO_GATE if blur.line_time_s <= 0 else
                np.ascontiguousarray(_gate(blur, np.arange(y0, y1 + 1), st.times), np.float64))
        g, _, _ = _shift_kernel(st.x + st.dx, st.y + st.dy, st.weights, gate,
                                blur.line_time_s > 0, y0, x0, h, w, reach, gt, dt, u0, inv,
                                False)
        model += st.flux * g
    ref = stars[max(members, key=lambda i: stars[i].flux)]
    hy = math.ceil(np.max(np.abs(ref.dy)) + reach)
    hx = math.ceil(np.max(np.abs(ref.dx)) + reach)
    k, _, _ = _shift_kernel(hx + ref.dx, hy + ref.dy, ref.weights, _NO_GATE, False, 0, 0,
                            2 * hy + 1, 2 * hx + 1, reach, gt, dt, u0, inv, False)
    num, den = _correlate_same(
        _residual_maps(model, var_bg[y0:y1 + 1, x0:x1 + 1], img[y0:y1 + 1, x0:x1 + 1],
                       float(background), float(gain[0] or 0.0), float(gain[1])),
        np.stack([k, k * k]))
    # not on a member's own track (within RESIDUAL_EXCLUDE_SIGMAS PSF sigma): there the
    # residual of the member's own light would be taken for a second star
    ci = np.concatenate([np.clip(np.rint(stars[i].x + stars[i].dx - x0).astype(np.int64), 0,
                                 w - 1) for i in members])
    ri = np.concatenate([np.clip(np.rint(stars[i].y + stars[i].dy - y0).astype(np.int64), 0,
                                 h - 1) for i in members])
    near = _near_track(ri, ci, h, w, RESIDUAL_EXCLUDE_SIGMAS * psf + 0.5)
    snr, py, px = _snr_peak(num, den, near)
    return (snr, float(x0 + px), float(y0 + py), float(num[py, px] / max(den[py, px], 1e-300)))


@numba.njit(cache=True, nogil=True)
def _residual_maps(model, var_bg, img, background, gain, prnu):  # pragma: no cover
    """(2, h, w): ``r / var`` and ``1 / var`` of the residual ``r = img - B - model`` with
    ``var = var_bg + s / gain + (prnu s)^2``, ``s = max(model, 0)`` (the terms whose gain /
    prnu is 0 left out): the matched filter's inputs of :func:`_residual_peaks`."""
    h, w = model.shape
    out = np.empty((2, h, w))
    for r in range(h):
        for c in range(w):
            m = model[r, c]
            v = np.float64(var_bg[r, c])
            s = max(m, 0.0)
            if gain != 0.0:
                v += s / gain
            if prnu != 0.0:
                v += (prnu * s) * (prnu * s)
            out[0, r, c] = (np.float64(img[r, c]) - background - m) / v
            out[1, r, c] = 1.0 / v
    return out


@numba.njit(cache=True, nogil=True)
def _snr_peak(num, den, near):  # pragma: no cover
    """The largest ``num / sqrt(max(den, 1e-300))`` off ``near`` (the first in row-major
    order on ties) and its (row, col); (-inf, 0, 0) where every pixel is near."""
    h, w = num.shape
    best = -np.inf
    br, bc = 0, 0
    for r in range(h):
        for c in range(w):
            if near[r, c]:
                continue
            v = num[r, c] / math.sqrt(max(den[r, c], 1e-300))
            if v > best:
                best, br, bc = v, r, c
    return best, br, bc


def _add_residual_trails(members, stars, img, var_bg, psf, gain, blur, camera, omega, init,
                         bkg, threshold_snr, extra):
    """Deblend undetected neighbours (module notes, "Residual trails"): while the group's
    residual holds a trail of matched-filter SNR >= ``threshold_snr`` (and fewer than
    :data:`MAX_RESIDUAL_TRAILS` were added), add it as a nuisance member and refit the
    group. Returns the members (the added ones last) and ``init`` (grown)."""
    members = list(members)
    for _ in range(MAX_RESIDUAL_TRAILS):
        snr, x, y, amp = _residual_peaks(members, stars, img, var_bg, psf, gain, blur,
                                         float(bkg[members[0]]))
        if not snr >= threshold_snr:
            break
        st = _Star()
        st.x, st.y, st.flux, st.ok = x, y, max(amp, 1e-3), True
        _samples(camera, blur, st, omega, psf)
        stars.append(st)
        extra.append(len(stars) - 1)
        init = np.vstack([init, [[x, y]]])
        members.append(len(stars) - 1)
        _fit_members(members, stars, img, var_bg, psf, gain, blur, camera, omega, init, bkg)
    return members, init


def _censor_spikes(members, stars, img, var_bg, psf, gain, blur, background):
    """Spikes in a fitted group's residual (:data:`SPIKE_SIGMA`, :data:`SPIKE_RATIO`):
    their variance is set to infinity in ``var_bg`` (weight 0 from then on, as a saturated
    pixel's); returns how many, and the group's pixels (:class:`_Group`, as they were
    before any was censored)."""
    grp = _Group(members, stars, img, var_bg, psf, 0.0, blur)
    if len(members) == 1 and blur.line_time_s <= 0 and not _spike_candidates(
            grp, stars[members[0]], psf, gain, background):
        return 0, grp  # the usual case, compiled: nothing above SPIKE_SIGMA
    models = _models(grp, stars, blur, psf, with_d=False)
    fl = [stars[i].flux for i in members]
    mu = background + sum(f * g for (g, _), f in zip(models, fl, strict=True))
    z = (grp.data - mu) / _sd(grp, models, fl, gain)
    cand = np.flatnonzero(z > SPIKE_SIGMA)
    if cand.size == 0:
        return 0, grp
    h, w = grp.rows.size, grp.cols.size
    zz = np.zeros(h * w)
    zz[grp.mask] = z
    zz = np.pad(zz.reshape(h, w), 1)
    flat = np.flatnonzero(grp.mask)[cand]
    n = 0
    for r, c in zip(*np.divmod(flat, w), strict=True):
        nb = zz[r:r + 3, c:c + 3].ravel()
        if zz[r + 1, c + 1] > SPIKE_RATIO * np.median(np.delete(nb, 4)):
            var_bg[grp.rows[r], grp.cols[c]] = np.inf
            n += 1
    return n, grp


def _spike_candidates(grp: _Group, st: _Star, psf_sigma_px, gain, background) -> int:
    """How many pixels of a lone star's box (global shutter) lie above :data:`SPIKE_SIGMA`
    of its fitted model: :func:`_censor_spikes`' ``z`` by :func:`_spike_kernel`."""
    gt, dt, u0, inv = _profile_table(psf_sigma_px)
    gn, prnu = gain
    return int(_spike_kernel(st.x + st.dx, st.y + st.dy,
                             np.ascontiguousarray(st.weights, np.float64), grp.data_box,
                             grp.var_box, int(grp.rows[0]), int(grp.cols[0]),
                             WINDOW_SIGMAS * float(psf_sigma_px) + 1.0, gt, dt, u0, inv,
                             float(st.flux), float(background), float(gn or 0.0),
                             float(prnu), SPIKE_SIGMA))


@numba.njit(cache=True, nogil=True)
def _spike_kernel(xs, ys, wts, data, var_bg, row0, col0, reach, tab_g, tab_d, tab_u0,
                  tab_inv, flux, background, gain, prnu, spike_sigma):  # pragma: no cover
    """The count of :func:`_censor_spikes`' ``z > spike_sigma`` for one star on its box:
    its :func:`_shift_kernel` model, ``mu = B + F g``, the pixel sigmas of :func:`_sd`
    (``gain`` 0: no shot noise), numpy's operations in numpy's order."""
    h, w = data.shape
    g, _, _ = _shift_kernel(xs, ys, wts, np.zeros((1, 1)), False, row0, col0, h, w, reach,
                            tab_g, tab_d, tab_u0, tab_inv, False)
    n = 0
    for r in range(h):
        for c in range(w):
            fg = flux * g[r, c]
            if (data[r, c] - (background + fg)) / _pixel_sd(var_bg[r, c], fg, gain,
                                                           prnu) > spike_sigma:
                n += 1
    return n


def _width_scores(grp: _Group, stars, blur, psf_sigma_px, gain):
    """Per member of a fitted group: the score (Rao) test of the optical PSF's width, and
    the one Gauss-Newton step of the width it asks for (module notes, "PSF width test").

    The direction is the model's derivative by its PSF sigma (forward difference of
    :data:`PSF_WIDTH_STEP`: its O(step) error is 1 % of the derivative),
    ``h = F_k dg_k / d sigma``, made orthogonal (weight ``1 / var``) to every nuisance of the
    group: each member's flux and position and the background. On a star (the model
    holds) ``z = h^T W r / sqrt(h^T W h)`` is N(0, 1) to first order; a signal sharper than
    the PSF (a cosmic-ray track's charge in a few pixels) pulls it negative.

    Returns
    -------
    z : ndarray (k,)
        The width score in sigma (negative: sharper than the PSF).
    dsigma : ndarray (k,)
        ``h^T W r / h^T W h``: the width change it asks for, in PSF sigmas.
    """
    eps = PSF_WIDTH_STEP * psf_sigma_px
    sts = [stars[i] for i in grp.idx]
    off = np.concatenate([[0], np.cumsum([st.dx.size for st in sts])]).astype(np.int64)
    gated = grp.gates[0] is not None
    gn, prnu = gain
    z, ds = _width_kernel(
        np.concatenate([st.x + st.dx for st in sts]), np.concatenate([st.y + st.dy for st in sts]),
        np.concatenate([st.weights for st in sts]).astype(np.float64), off,
        np.ascontiguousarray(np.concatenate(grp.gates, axis=1), np.float64) if gated
        else _NO_GATE, gated, int(grp.rows[0]), int(grp.cols[0]), grp.rows.size,
        grp.cols.size, WINDOW_SIGMAS * float(psf_sigma_px) + 1.0,
        WINDOW_SIGMAS * float(psf_sigma_px + eps) + 1.0, *_profile_table(psf_sigma_px),
        *_profile_table(psf_sigma_px + eps), np.flatnonzero(grp.mask),
        np.ascontiguousarray(grp.data, np.float64), np.ascontiguousarray(grp.var_bg, np.float64),
        np.array([st.flux for st in sts], np.float64), float(grp.background),
        float(gn or 0.0), float(prnu), float(eps), float(psf_sigma_px))
    return z, ds


@numba.njit(cache=True, nogil=True)
def _width_kernel(xs, ys, wts, off, gates, gated, row0, col0, h, w, reach, reach_hi, tab_g,
                  tab_d, tab_u0, tab_inv, hi_g, hi_d, hi_u0, hi_inv, pix, data, var_bg,
                  fluxes, background, gain, prnu, eps, psf):  # pragma: no cover
    """:func:`_width_scores` compiled: each star's :func:`_shift_kernel` model at the PSF's
    sigma (with its shift derivatives) and at ``sigma + eps`` (tables ``hi_*``, reach
    ``reach_hi``) on the group's pixels ``pix`` (flat box indices), the nuisances' design
    matrix (1, then g_j, F_j dg_j/dx, F_j dg_j/dy per star) and its weighted
    pseudo-inverse, each star's width direction made orthogonal to it and its score."""
    k = off.size - 1
    m = pix.size
    p = 3 * k + 1
    gs = np.empty((k, m))
    hs = np.empty((k, m))
    a = np.empty((m, p))
    s = np.zeros(m)
    for i in range(m):
        a[i, 0] = 1.0
    for j in range(k):
        lo, hi = off[j], off[j + 1]
        gate = np.ascontiguousarray(gates[:, lo:hi]) if gated else np.zeros((1, 1))
        g, gdx, gdy = _shift_kernel(xs[lo:hi], ys[lo:hi], wts[lo:hi], gate, gated, row0, col0,
                                    h, w, reach, tab_g, tab_d, tab_u0, tab_inv, True)
        gh, _, _ = _shift_kernel(xs[lo:hi], ys[lo:hi], wts[lo:hi], gate, gated, row0, col0, h,
                                 w, reach_hi, hi_g, hi_d, hi_u0, hi_inv, False)
        g, gdx, gdy, gh = g.ravel(), gdx.ravel(), gdy.ravel(), gh.ravel()
        f = fluxes[j]
        for i in range(m):
            q = pix[i]
            gs[j, i] = g[q]
            hs[j, i] = gh[q]
            s[i] += f * g[q]
            a[i, 1 + 3 * j] = g[q]
            a[i, 2 + 3 * j] = f * gdx[q]
            a[i, 3 + 3 * j] = f * gdy[q]
    wt = np.empty(m)
    r = np.empty(m)
    for i in range(m):
        sd = _pixel_sd(var_bg[i], s[i], gain, prnu)
        wt[i] = 1.0 / (sd * sd)
        r[i] = data[i] - (background + s[i])
    aw = a * wt.reshape(m, 1)
    z = np.full(k, np.nan)
    ds = np.full(k, np.nan)
    try:
        ata_inv = np.linalg.pinv(np.dot(a.T, aw))
    except Exception:  # no SVD
        return z, ds
    for j in range(k):
        hv = fluxes[j] * (hs[j] - gs[j]) / eps * psf  # per PSF sigma
        hv = hv - np.dot(a, np.dot(ata_inv, np.dot(aw.T, hv)))
        hwh = np.sum(hv * hv * wt)
        if hwh > 0 and math.isfinite(hwh):
            sc = np.sum(hv * r * wt)
            z[j] = sc / math.sqrt(hwh)
            ds[j] = sc / hwh
    return z, ds


#: the finite-difference offsets (x, y) of :func:`_full_jacobian`'s tracks (px): the star,
#: x +- h, y +- h, then (with the rate) six at the star for omega +- h_w e_a
_FD_OFFSETS = {
    False: (np.array([0.0, FD_STEP_PX, -FD_STEP_PX, 0.0, 0.0]),
            np.array([0.0, 0.0, 0.0, FD_STEP_PX, -FD_STEP_PX])),
    True: (np.array([0.0, FD_STEP_PX, -FD_STEP_PX, 0.0, 0.0] + [0.0] * 6),
           np.array([0.0, 0.0, 0.0, FD_STEP_PX, -FD_STEP_PX] + [0.0] * 6))}


def _full_jacobian(group: _Group, stars, blur, camera, omega, psf_sigma_px, gain, fluxes,
                   background, with_rate: bool):
    """Weighted residual (m,), Jacobian of the group's own parameters (m, 3k + 1) and of the
    rate (m, 3), with the exact track (its Jacobian by central differences); the models and
    the columns from :func:`_jacobian_columns`."""
    h, hw = FD_STEP_PX, FD_STEP_RAD_S
    p = 5 if with_rate else 2
    # the tracks at (x, y), (x +- h, y), (x, y +- h) and, with the rate, at omega +- hw e_a
    ws = np.tile(np.asarray(omega, float), (11 if with_rate else 5, 1))
    if with_rate:
        for a in range(3):
            ws[5 + 2 * a, a] += hw
            ws[6 + 2 * a, a] -= hw
    dx_fd, dy_fd = _FD_OFFSETS[with_rate]
    txs, tys, jacs, gates = [], [], [], []
    for i in group.idx:
        st = stars[i]
        t = (st.times - st.t_ref).reshape(1, -1)
        tx, ty = _track_rows(camera, st.x + dx_fd, st.y + dy_fd, ws,
                             np.repeat(t, dx_fd.size, axis=0))
        jac = np.empty((st.times.size, 2, p))
        jac[:, 0, 0], jac[:, 1, 0] = (tx[1] - tx[2]) / (2 * h), (ty[1] - ty[2]) / (2 * h)
        jac[:, 0, 1], jac[:, 1, 1] = (tx[3] - tx[4]) / (2 * h), (ty[3] - ty[4]) / (2 * h)
        if with_rate:
            for a in range(3):
                jac[:, 0, 2 + a] = (tx[5 + 2 * a] - tx[6 + 2 * a]) / (2 * hw)
                jac[:, 1, 2 + a] = (ty[5 + 2 * a] - ty[6 + 2 * a]) / (2 * hw)
        txs.append(tx[0])
        tys.append(ty[0])
        jacs.append(jac)
        gates.append(_gate(blur, group.rows, st.times))
    off = np.zeros(len(txs) + 1, np.int64)
    off[1:] = np.cumsum([x.size for x in txs])
    gated = gates[0] is not None
    gt, dt, u0, inv = _profile_table(psf_sigma_px)
    gn, prnu = gain
    one = len(txs) == 1
    return _jacobian_columns(
        txs[0] if one else np.concatenate(txs), tys[0] if one else np.concatenate(tys),
        np.ascontiguousarray(stars[group.idx[0]].weights, np.float64) if one else
        np.concatenate([stars[i].weights for i in group.idx]).astype(np.float64),
        jacs[0] if one else np.concatenate(jacs), off,
        np.ascontiguousarray(np.concatenate(gates, axis=1), np.float64) if gated else _NO_GATE,
        gated, int(group.rows[0]), int(group.cols[0]), group.rows.size, group.cols.size,
        WINDOW_SIGMAS * float(psf_sigma_px) + 1.0, gt, dt, u0, inv,
        np.flatnonzero(group.mask), np.asarray(fluxes, np.float64), float(background),
        group.data, group.var_bg, float(gn or 0.0), float(prnu))


@numba.njit(cache=True, nogil=True)
def _jacobian_columns(txs, tys, wts, jacs, off, gates, gated, row0, col0, h, w, reach, tab_g,
                      tab_d, tab_u0, tab_inv, pix, fluxes, background, data, var_bg, gain,
                      prnu):  # pragma: no cover
    """:func:`_full_jacobian` from the k stars' tracks (``txs``, ``tys``, ``wts`` and the
    track Jacobians ``jacs`` (n, 2, p) of star j at ``off[j]:off[j+1]``; ``gates`` (h,
    sum n_j) as :func:`_shift_kernel`'s): each star's :func:`_trail_kernel` on the box, on
    the group's pixels ``pix`` (flat box indices), the model ``mu = B + sum F_j g_j``, the
    pixel sigmas of :func:`_sd` (``gain`` 0: no shot noise) and the whitened residual and
    columns (F_j dg_j/dx, F_j dg_j/dy, g_j per star, 1; the rate's sum F_j dg_j/d omega):
    numpy's operations in numpy's order."""
    k = off.size - 1
    p = jacs.shape[2]
    m = pix.size
    jl = np.empty((m, 3 * k + 1))
    jw = np.zeros((m, 3))
    mu = np.full(m, background)
    s = np.zeros(m)
    for j in range(k):
        a, b = off[j], off[j + 1]
        gate = gates[:, a:b] if gated else np.ones((h, b - a))
        g, dg = _trail_kernel(txs[a:b], tys[a:b], wts[a:b], jacs[a:b], gate, row0, col0, h,
                              w, reach, tab_g, tab_d, tab_u0, tab_inv)
        gf = g.reshape(h * w)
        dgf = dg.reshape(p, h * w)
        f = fluxes[j]
        for i in range(m):
            q = pix[i]
            mu[i] += f * gf[q]
            s[i] += f * gf[q]
            jl[i, 3 * j] = f * dgf[0, q]
            jl[i, 3 * j + 1] = f * dgf[1, q]
            jl[i, 3 * j + 2] = gf[q]
            for u in range(p - 2):
                jw[i, u] += f * dgf[2 + u, q]
    res = np.empty(m)
    for i in range(m):
        sd = _pixel_sd(var_bg[i], s[i], gain, prnu)
        res[i] = (data[i] - mu[i]) / sd
        jl[i, 3 * k] = 1.0 / sd
        for u in range(3 * k):
            jl[i, u] = jl[i, u] / sd
        for u in range(3):
            jw[i, u] = jw[i, u] / sd
    return res, jl, jw


def _start_jacobians(camera, sts, omega, with_rate: bool):
    """The exposure-start positions (each track at its window's start) of the stars ``sts``
    and their Jacobians (k, 2, 5) with respect to (x_mid, y_mid, omega), by central
    differences, all stars' 11 tracks in one call."""
    h, hw = FD_STEP_PX, FD_STEP_RAD_S
    k = len(sts)
    dxy = np.array([0.0, h, -h, 0.0, 0.0, 0, 0, 0, 0, 0, 0])
    dyy = np.array([0.0, 0.0, 0.0, h, -h, 0, 0, 0, 0, 0, 0])
    ws = np.tile(np.asarray(omega, float), (11, 1))
    for a in range(3):
        ws[5 + 2 * a, a] += hw
        ws[6 + 2 * a, a] -= hw
    xs = np.concatenate([st.x + dxy for st in sts])
    ys = np.concatenate([st.y + dyy for st in sts])
    dt = np.repeat([st.t_first - st.t_ref for st in sts], 11)[:, None]
    tx, ty = _track_rows(camera, xs, ys, np.tile(ws, (k, 1)), dt)
    tx, ty = tx[:, 0].reshape(k, 11), ty[:, 0].reshape(k, 11)
    j = np.zeros((k, 2, 5))
    j[:, 0, 0], j[:, 1, 0] = (tx[:, 1] - tx[:, 2]) / (2 * h), (ty[:, 1] - ty[:, 2]) / (2 * h)
    j[:, 0, 1], j[:, 1, 1] = (tx[:, 3] - tx[:, 4]) / (2 * h), (ty[:, 3] - ty[:, 4]) / (2 * h)
    if with_rate:
        for a in range(3):
            j[:, 0, 2 + a] = (tx[:, 5 + 2 * a] - tx[:, 6 + 2 * a]) / (2 * hw)
            j[:, 1, 2 + a] = (ty[:, 5 + 2 * a] - ty[:, 6 + 2 * a]) / (2 * hw)
    return tx[:, 0], ty[:, 0], j


def _column(table: pd.DataFrame, name: str):
    """A column's values: its numpy array where its dtype is numpy's (no wrapper to index),
    else its extension array (strings, nullable types: their dtype kept)."""
    col = table[name]
    return col.to_numpy() if isinstance(col.dtype, np.dtype) else col.array


def gauss_newton_trails(image, camera, blur, detections: pd.DataFrame, *, variance,
                        gain_e_per_dn: float | None = None, prnu_frac: float = 0.0,
                        steps: int = 1) -> pd.DataFrame:
    """Gauss-Newton steps of fitted trails' (x, y, F, B) on a changed frame, the rate held:
    the update of a converged :func:`fit_trails` solution to a small change of its data
    (another star's light taken out), at the cost of one Jacobian a step instead of a fit.

    The trails whose boxes overlap step together with one background (the fit's groups);
    each step solves the whitened normal equations ``(J^T J) d = J^T r`` of the model of
    the module notes at the current values (the track's Jacobian by central differences,
    as the fit's covariance), ``r`` the residual on ``image``.

    Parameters
    ----------
    image : ndarray (H, W)
        The changed frame (DN).
    camera : starbench.scenes.Camera
    blur : MotionBlur
        The rate (held) and exposure.
    detections : pandas.DataFrame
        The fitted rows: ``x_px``, ``y_px`` (mid-exposure), ``flux``, ``background``.
    variance : ndarray (H, W)
        Pixel variances without the rows' own light (DN^2; ``inf``: no weight).
    gain_e_per_dn : float, optional
        The rows' own shot noise; None: none.
    prnu_frac : float
        rms gain non-uniformity of their light.
    steps : int
        Gauss-Newton steps (>= 1).

    Returns
    -------
    pandas.DataFrame
        Indexed as ``detections``: ``x_px, y_px`` (and ``x, y, x_mid_px, y_mid_px``, and
        ``x_start_px, y_start_px`` where given, moved with them), ``flux``, ``background``
        stepped, ``fit_ok`` (the input's, where given) and
        ``gn_step_px`` (the position's total move, the refused step's included) and
        ``gn_ok``: False where a step was singular or would have moved a position of its
        group by more than :data:`GN_MAX_STEP_PX` in all (then the group's rows keep the
        input's values: such a change asks for a fit).
    """
    if int(steps) < 1:
        msg = f"steps must be >= 1 (Gauss-Newton steps), got {steps}"
        raise ValueError(msg)
    psf = float(camera.psf_sigma_px)
    omega = np.asarray(blur.omega_rad_s, float)
    img = np.asarray(image)
    var = np.asarray(variance)
    gain = (float(gain_e_per_dn) if gain_e_per_dn else None, float(prnu_frac))
    det = detections
    n = len(det)
    xin = det["x_px"].to_numpy(float)
    yin = det["y_px"].to_numpy(float)
    fin = det["flux"].to_numpy(float)
    stars = []
    for k in range(n):
        st = _Star()
        st.x, st.y, st.flux, st.ok = float(xin[k]), float(yin[k]), max(float(fin[k]), 1e-3), True
        _samples(camera, blur, st, omega, psf)
        stars.append(st)
    x0 = np.array([st.x for st in stars])
    y0 = np.array([st.y for st in stars])
    b_in = (det["background"].to_numpy(float) if "background" in det else np.full(n, np.nan))
    bkg = b_in.copy()
    ok = np.ones(n, bool)
    tried = np.zeros(n)
    for idx in _groups([_box(st, psf, img.shape, 0.0) for st in stars]):
        b = b_in[idx]
        bg = float(np.mean(b[np.isfinite(b)])) if np.isfinite(b).any() else None
        for _ in range(int(steps)):
            grp = _Group(idx, stars, img, var, psf, 0.0, blur)
            if bg is None:
                bg = grp.background  # the box's median
            fl = [stars[i].flux for i in idx]
            r, jl, _ = _full_jacobian(grp, stars, blur, camera, omega, psf, gain, fl, bg,
                                      False)
            try:
                d = np.linalg.solve(jl.T @ jl, jl.T @ r)
            except np.linalg.LinAlgError:
                ok[idx] = False
                break
            if not np.all(np.isfinite(d)):
                ok[idx] = False
                break
            reach = np.array([math.hypot(stars[i].x + float(d[3 * j]) - x0[i],
                                         stars[i].y + float(d[3 * j + 1]) - y0[i])
                              for j, i in enumerate(idx)])
            if np.any(reach > GN_MAX_STEP_PX):  # beyond the linearisation: input kept
                ok[idx] = False
                tried[idx] = reach
                break
            for j, i in enumerate(idx):
                st = stars[i]
                st.x += float(d[3 * j])
                st.y += float(d[3 * j + 1])
                st.flux = max(st.flux + float(d[3 * j + 2]), 1e-3)
                _samples(camera, blur, st, omega, psf)
            bg += float(d[-1])
        bkg[idx] = bg
    xs = np.array([st.x for st in stars])
    ys = np.array([st.y for st in stars])
    move = np.maximum(np.hypot(xs - x0, ys - y0), tried)
    xs, ys = np.where(ok, xs, x0), np.where(ok, ys, y0)
    out = {"x_px": xs, "y_px": ys, "x": xs, "y": ys, "x_mid_px": xs, "y_mid_px": ys}
    for c, dv in (("x_start_px", xs - x0), ("y_start_px", ys - y0)):
        if c in det:
            out[c] = det[c].to_numpy(float) + dv
    out["flux"] = np.where(ok, [st.flux for st in stars], fin) if n else np.zeros(0)
    out["background"] = np.where(ok, bkg, b_in)
    if "fit_ok" in det:
        out["fit_ok"] = det["fit_ok"].to_numpy(bool)
    out["gn_step_px"] = move
    out["gn_ok"] = ok
    return pd.DataFrame(out, index=det.index)


def fit_trails(image, camera, blur, detections: pd.DataFrame, *, background,
               omega_sigma_rad_s: float = 0.0, gain_e_per_dn: float | None = None,
               prnu_frac: float = 0.0,
               refine_rate: bool = True, prune_snr: float | None = None,
               residual_snr: float | None = None, saturated=None,
               width_test: bool = True, width_scores: bool = True,
               pixel_variance=None) -> TrailFit:
    """Maximum-likelihood trail fit of every detection, deblended, with the common rate
    (module notes).

    Parameters
    ----------
    image : ndarray (H, W)
        The calibrated frame (DN).
    camera : starbench.scenes.Camera
        Projection, distortion and the optical PSF sigma (``psf_sigma_px``).
    blur : MotionBlur
        The rate given (``omega_rad_s``: the truth or a gyro's reading), the exposure and the
        rolling read-out (:func:`~starbench.processing.motion_blur_for`).
    detections : pandas.DataFrame
        :func:`~starbench.processing.detect_trails`' table (``x_mid_px``, ``y_mid_px``,
        ``flux``, ``snr``, ``trail_length_px`` are used).
    background : Background
        The calibrated frame's background mesh (its ``rms`` is the pixel noise).
    omega_sigma_rad_s : float
        1-sigma of each rate component (rad/s); 0: the rate is known, not refined.
    gain_e_per_dn : float, optional
        Conversion gain for the star's own shot noise (module notes); None: none.
    prnu_frac : float
        rms gain non-uniformity left in the frame (no master flat): adds ``(prnu s)^2`` to a
        pixel of star signal s, as the bound counts it.
    refine_rate : bool
        Refine the rate jointly when it is uncertain.
    prune_snr : float, optional
        In a group of overlapping trails, the member with the lowest fitted flux over its
        sigma is dropped while that is below this (a second detection of one trail), and
        the group refitted, and one fitted alone when its F / sigma is below this less
        :data:`SINGLE_PRUNE_MARGIN_SIGMA`; None: none dropped.
    residual_snr : float, optional
        Add to each group the residual trails (undetected neighbours) whose matched-filter
        SNR on the group's residual reaches this, as nuisance members (not reported);
        None: none added.
    saturated : ndarray of bool (H, W), optional
        Pixels the ADC clipped (read on the raw frame): they take no part in the fit, the
        screening or the residual search (module notes, "Saturation"); None: none.
    width_test : bool
        Drop the detections (and residual trails) sharper than the optical PSF (module
        notes, "PSF width test"; ``psf_width_z`` below -:data:`PSF_WIDTH_REJECT_SIGMA`).
    width_scores : bool
        Compute the ``psf_width_*`` columns (True with ``width_test``); False: NaN, no
        test.
    pixel_variance : ndarray (H, W), optional
        The pixel variances without the fitted stars' own light (DN^2), in place of
        ``background.rms`` squared; None: that.

    Returns
    -------
    TrailFit
        ``detections``: the input's columns with ``x_px, y_px`` (= ``x, y`` = ``x_mid_px,
        y_mid_px``, the fitted mid-exposure position), ``x_start_px, y_start_px``, ``flux``
        (fitted F, DN), ``background`` (the group's B), ``cov_xx, cov_xy, cov_yy`` (mid, px^2),
        ``cov_start_xx, cov_start_xy, cov_start_yy``, ``sigma_px`` (sqrt of the mean of the
        two variances), ``fit_snr`` (F over its sigma), ``group`` and ``group_size``
        (deblended groups), ``fit_ok``, ``x_init_px, y_init_px`` (the detector's),
        ``residual_trail`` (a residual trail reported, module notes; its detector columns
        NaN, ``snr`` its fitted one), ``psf_width_z``, ``psf_width_dsigma`` (module notes,
        "PSF width test").
    """
    psf = float(camera.psf_sigma_px)
    width_scores = bool(width_scores or width_test)
    omega0 = np.asarray(blur.omega_rad_s, float)
    omega = omega0.copy()
    img = np.asarray(image)
    if img.dtype not in (np.float32, np.float64):  # the compiled passes read it as it is
        img = img.astype(np.float64)  # (a FITS file's big-endian or integer pixels)
    var_bg = (np.square(background.rms, dtype=np.float64) if pixel_variance is None
              else np.array(pixel_variance, np.float64))  # a copy: spikes write inf to it
    if saturated is not None and np.any(saturated):
        # a clipped pixel's likelihood is P(signal >= level): flat in the position over the
        # core of a saturated trail, so it carries ~no position information, and as a
        # measured value (the level, not the signal) it biases the fit. Infinite variance
        # is weight 0 everywhere the variance enters (residual, Jacobian, matched filters);
        # the bound drops the same pixels (pixel_fisher's ``saturation``)
        var_bg[np.asarray(saturated, bool)] = np.inf  # var_bg is this call's own array
    gain = (float(gain_e_per_dn) if gain_e_per_dn else None, float(prnu_frac))
    det = detections.reset_index(drop=True)
    n = len(det)
    stars: list[_Star] = []
    for x0, y0, f0 in zip(det["x_mid_px"].to_numpy(float), det["y_mid_px"].to_numpy(float),
                          det["flux"].to_numpy(float), strict=True):
        st = _Star()
        st.x, st.y = float(x0), float(y0)
        st.flux = max(float(f0), 1e-3)
        st.ok = True
        _samples(camera, blur, st, omega, psf)
        stars.append(st)
    init = np.array([[s.x, s.y] for s in stars]).reshape(-1, 2)
    bkg = np.zeros(n)
    extra: list[int] = []
    gid = np.zeros(n, int)
    gsize = np.ones(n, int)
    objs = []
    pruned = np.zeros(n, bool)
    extra_group: dict[int, int] = {}
    n_spikes = 0
    # trails whose windows overlap are fitted together (deblending); a member whose flux
    # is not significant there (a second detection of one trail) is dropped
    groups = _groups([_box(st, psf, img.shape, 0.0) for st in stars])
    snr_det = det["snr"].to_numpy(float) if "snr" in det else np.zeros(n)
    bkg = np.zeros(n + MAX_RESIDUAL_TRAILS * len(groups))  # residual trails' slots
    for idx in groups:
        members = list(idx)
        if len(members) > 1 and prune_snr is not None:
            members = _screen(members, snr_det, stars, img, var_bg, psf, gain, blur, camera,
                              omega, init, bkg, float(prune_snr))
            pruned[[i for i in idx if i not in members]] = True
        if len(members) == 1:
            _fit_members(members, stars, img, var_bg, psf, gain, blur, camera, omega, init,
                         bkg)
            if prune_snr is not None and -np.inf < stars[members[0]].snr < (
                    float(prune_snr) - SINGLE_PRUNE_MARGIN_SIGMA):
                pruned[members[0]] = True  # no trail there (SINGLE_PRUNE_MARGIN_SIGMA)
                continue
        while len(members) > 1:
            snr = _fit_members(members, stars, img, var_bg, psf, gain, blur, camera, omega,
                               init, bkg)
            if prune_snr is None:
                break
            worst = int(np.argmin(snr))
            if snr[worst] >= prune_snr:
                break
            pruned[members[worst]] = True
            del members[worst]
            if len(members) == 1:  # alone again
                _fit_members(members, stars, img, var_bg, psf, gain, blur, camera, omega,
                             init, bkg)
        if residual_snr is not None and members:
            members, init = _add_residual_trails(members, stars, img, var_bg, psf, gain,
                                                 blur, camera, omega, init, bkg,
                                                 float(residual_snr), extra)
            # a detection whose light the residual trails took (a piece of a brighter trail
            # cut by the frame's edge) is dropped by the lone detection's rule
            low = [i for i in members if i < n and prune_snr is not None and len(members) > 1
                   and -np.inf < stars[i].snr < float(prune_snr) - SINGLE_PRUNE_MARGIN_SIGMA]
            if low:
                pruned[low] = True
                members = [i for i in members if i not in low]
                _fit_members(members, stars, img, var_bg, psf, gain, blur, camera, omega,
                             init, bkg)
        spiked, grp = ((0, None) if not members else _censor_spikes(
            members, stars, img, var_bg, psf, gain, blur, float(bkg[members[0]])))
        if spiked:
            n_spikes += 1
            _fit_members(members, stars, img, var_bg, psf, gain, blur, camera, omega, init,
                         bkg)
        g = len(objs)
        real = [i for i in members if i < n]
        for i in members:
            if i >= n:
                extra_group[i] = g
        gid[real] = g
        gsize[real] = len(real)
        if spiked or grp is None:  # refitted (or no member): its pixels now
            grp = _Group(members, stars, img, var_bg, psf, 0.0, blur)
        grp.background = float(bkg[members[0]])
        objs.append(grp)
    with_rate = bool(refine_rate and omega_sigma_rad_s > 0 and n > 0)
    prior = (np.eye(3) / float(omega_sigma_rad_s) ** 2) if omega_sigma_rad_s > 0 else None
    s_inv = np.zeros((3, 3))
    steps = 0
    blocks = []
    for step in range(RATE_STEPS + 1 if with_rate else 1):
        blocks = []
        s_mat = prior.copy() if with_rate else np.zeros((3, 3))
        rhs = -prior @ (omega - omega0) if with_rate else np.zeros(3)
        if with_rate and step > 0:  # the tracks changed with the rate: their windows too
            for k, grp in enumerate(objs):
                bg = grp.background
                objs[k] = _Group(grp.idx, stars, img, var_bg, psf, INIT_MARGIN_PX, blur)
                objs[k].background = bg
        for grp in objs:
            fl = [stars[i].flux for i in grp.idx]
            r, jl, jw = _full_jacobian(grp, stars, blur, camera, omega, psf, gain, fl,
                                       grp.background, with_rate)
            a = jl.T @ jl
            try:
                a_inv = np.linalg.inv(a)
            except np.linalg.LinAlgError:
                a_inv = np.linalg.pinv(a)
            b = jl.T @ jw
            gl = jl.T @ r
            blocks.append((a_inv, b, gl))
            if with_rate:
                s_mat += jw.T @ jw - b.T @ a_inv @ b
                rhs += jw.T @ r - b.T @ a_inv @ gl
        if not with_rate or step == RATE_STEPS:
            break
        s_inv = np.linalg.inv(s_mat)
        dw = s_inv @ rhs
        omega = omega + dw
        steps += 1
        for grp, (a_inv, b, gl) in zip(objs, blocks, strict=True):
            dl = a_inv @ (gl - b @ dw)
            for j, i in enumerate(grp.idx):
                st = stars[i]
                st.x += dl[3 * j]
                st.y += dl[3 * j + 1]
                st.flux = max(st.flux + dl[3 * j + 2], 1e-3)
                _samples(camera, blur, st, omega, psf)
            grp.background += dl[-1]
        # converged: every component moved by less than RATE_TOL of its own sigma (the
        # reduced system's), or of the prior's
        sd_w = np.sqrt(np.maximum(np.diag(s_inv), 0.0))
        if np.all(np.abs(dw) < RATE_TOL * sd_w) or (
                float(np.sqrt(dw @ dw)) < 1e-3 * float(omega_sigma_rad_s)):
            break
    if with_rate:
        s_inv = np.linalg.inv(s_mat)
    n_all = len(stars)  # the detections, then the residual trails
    cols = {c: np.full(n_all, np.nan) for c in (
        "x_start_px", "y_start_px", "cov_xx", "cov_xy", "cov_yy", "cov_start_xx",
        "cov_start_xy", "cov_start_yy", "fit_snr")}
    xm = np.array([s.x for s in stars[:n]]) if n else np.zeros(0)
    ym = np.array([s.y for s in stars[:n]]) if n else np.zeros(0)
    # every fitted star's, residual trails included (indexed as ``stars``)
    start_x, start_y, start_j = (_start_jacobians(camera, stars, omega, with_rate) if stars
                                 else (np.zeros(0), np.zeros(0), np.zeros((0, 2, 5))))
    wz = np.full(len(stars), np.nan)
    wds = np.full(len(stars), np.nan)
    for grp in objs if width_scores else ():  # the PSF width test on the final fit (notes)
        wz[grp.idx], wds[grp.idx] = _width_scores(grp, stars, blur, psf, gain)
    cols["psf_width_z"], cols["psf_width_dsigma"] = wz, wds
    for grp, (a_inv, b, _) in zip(objs, blocks, strict=True):
        cov_l = a_inv + (a_inv @ b @ s_inv @ b.T @ a_inv if with_rate else 0.0)
        cross = -a_inv @ b @ s_inv if with_rate else np.zeros((a_inv.shape[0], 3))
        for j, i in enumerate(grp.idx):
            st = stars[i]
            sl = slice(3 * j, 3 * j + 2)
            c2 = cov_l[sl, sl]
            vf = cov_l[3 * j + 2, 3 * j + 2]
            if len(grp.idx) > 1 and (not vf > 0 or st.flux / math.sqrt(vf) < SCAN_COV_SNR
                                     * math.sqrt(max(st.length, 0.0) / psf)):
                # a group's member below the change-point regime's SNR: its profile with
                # the others subtracted
                scan = _along_scan(st, img, var_bg, psf, camera, blur, omega,
                                   [(stars[o], stars[o].flux) for o in grp.idx if o != i])
                st.along = None if scan is None else scan[3:]
            along = getattr(st, "along", None)
            if along is not None and np.isfinite(along[0]):
                # the along-trail variance at least the scan's profile likelihood's
                # (module notes, "Covariance": the Fisher curvature misses a flat profile)
                u = along[1]
                v_fit = float(u @ c2 @ u)
                if along[0] > SCAN_COV_FACTOR * v_fit:
                    c2 = c2 + (along[0] - v_fit) * np.outer(u, u)
            full = np.zeros((5, 5))
            full[:2, :2] = c2
            if with_rate:
                full[:2, 2:] = cross[sl]
                full[2:, :2] = cross[sl].T
                full[2:, 2:] = s_inv
            xs, ys, js = float(start_x[i]), float(start_y[i]), start_j[i]
            cs = js @ full @ js.T
            cols["x_start_px"][i], cols["y_start_px"][i] = xs, ys
            cols["cov_xx"][i], cols["cov_xy"][i], cols["cov_yy"][i] = c2[0, 0], c2[0, 1], c2[1, 1]
            cols["cov_start_xx"][i], cols["cov_start_xy"][i] = cs[0, 0], cs[0, 1]
            cols["cov_start_yy"][i] = cs[1, 1]
            vf = cov_l[3 * j + 2, 3 * j + 2]
            cols["fit_snr"][i] = st.flux / math.sqrt(vf) if vf > 0 else np.nan
            bkg[i] = grp.background
    sharp = np.zeros(len(stars), bool)
    if width_test:  # sharper than the optical PSF: no star (module notes, "PSF width test")
        sharp = ((np.nan_to_num(wz, nan=0.0) < -PSF_WIDTH_REJECT_SIGMA)
                 & (np.nan_to_num(wds, nan=0.0) < PSF_WIDTH_MIN_FRACTION - 1.0))
        pruned |= sharp[:n]
    if prune_snr is not None:  # the lone detection's rule on the final fit (spikes censored)
        for grp in objs:
            real = [i for i in grp.idx if i < n and not pruned[i]]
            if len(real) == 1 and -np.inf < cols["fit_snr"][real[0]] < (
                    float(prune_snr) - SINGLE_PRUNE_MARGIN_SIGMA):
                pruned[real[0]] = True
    # residual trails at the threshold are detections too (module notes, "Residual trails")
    rep = [i for i in extra if i in extra_group and residual_snr is not None and stars[i].ok
           and cols["fit_snr"][i] >= float(residual_snr) and not sharp[i]]
    if rep:  # not on another group's detection (a group's box can hold another's star)
        tracks = [np.column_stack([stars[i].x + stars[i].dx, stars[i].y + stars[i].dy])
                  for i in range(n) if not pruned[i]]
        reach = RESIDUAL_EXCLUDE_SIGMAS * psf + 0.5
        kept_rep = []
        for i in rep:
            p_i = np.array([stars[i].x, stars[i].y])
            if not any(np.min(np.hypot(*(t - p_i).T)) <= reach for t in tracks):
                kept_rep.append(i)
                tracks.append(np.column_stack([stars[i].x + stars[i].dx,
                                               stars[i].y + stars[i].dy]))
        rep = kept_rep
    extra_rows = pd.DataFrame() if not rep else pd.DataFrame({
        "x_px": [stars[i].x for i in rep], "y_px": [stars[i].y for i in rep],
        "flux": [stars[i].flux for i in rep], "snr": cols["fit_snr"][rep],
        "trail_length_px": [stars[i].length for i in rep],
        "background": bkg[rep], **{c: v[rep] for c, v in cols.items()},
        "group": [extra_group[i] for i in rep], "fit_ok": True, "residual_trail": True})
    bkg = bkg[:n]
    stars = stars[:n]
    cols = {c: v[:n] for c, v in cols.items()}
    ok = np.array([s.ok for s in stars], bool) if n else np.zeros(0, bool)
    if n and (~ok).any():  # the detector's position and error scale
        from ..detection._trail_detect import position_sigma_px

        sig = position_sigma_px(det["snr"].to_numpy(float), det["trail_length_px"].to_numpy(
            float), psf)
        for c in ("cov_xx", "cov_yy", "cov_start_xx", "cov_start_yy"):
            cols[c][~ok] = sig[~ok] ** 2
        for c in ("cov_xy", "cov_start_xy"):
            cols[c][~ok] = 0.0
    new = {"x_init_px": init[:n, 0], "y_init_px": init[:n, 1],
           "x_px": xm, "x": xm, "x_mid_px": xm, "y_px": ym, "y": ym, "y_mid_px": ym,
           "flux": np.array([s.flux for s in stars]) if n else np.zeros(0),
           "background": bkg, **cols,
           "sigma_px": np.sqrt(0.5 * (cols["cov_xx"] + cols["cov_yy"])),
           "group": gid, "group_size": gsize, "fit_ok": ok,
           "residual_trail": np.zeros(n, bool)}
    kept = ~pruned
    # one table: the input's columns (updated in place), then the fit's new ones
    out = pd.DataFrame({c: (new[c] if c in new else _column(det, c))[kept] for c in [
        *det.columns, *(c for c in new if c not in det.columns)]})
    ok = ok[kept]
    if len(extra_rows):
        extra_rows["x"] = extra_rows["x_mid_px"] = extra_rows["x_init_px"] = extra_rows["x_px"]
        extra_rows["y"] = extra_rows["y_mid_px"] = extra_rows["y_init_px"] = extra_rows["y_px"]
        extra_rows["peak"] = extra_rows["snr"]
        extra_rows["sigma_px"] = np.sqrt(0.5 * (extra_rows["cov_xx"] + extra_rows["cov_yy"]))
        sizes = pd.concat([out["group"], extra_rows["group"]]).value_counts()
        out = pd.concat([out, extra_rows[[c for c in out.columns if c in extra_rows]]],
                        ignore_index=True)
        out["group_size"] = out["group"].map(sizes).to_numpy()
        ok = np.concatenate([ok, np.ones(len(extra_rows), bool)])
    info = {"n_fitted": int(ok.sum()), "n_failed": int((~ok).sum()),
            "n_pruned": int(pruned.sum()), "n_groups": len(objs),
            "n_deblended": int((gsize[~pruned] > 1).sum()),
            "n_residual_trails": len(extra), "n_residual_reported": len(extra_rows),
            "n_spike_groups": n_spikes, "n_width_rejected": int(sharp.sum()),
            "rate_refined": with_rate, "rate_steps": steps}
    cov_w = s_inv if with_rate else np.zeros((3, 3))
    return TrailFit(out, omega, cov_w, info)
