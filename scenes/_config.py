"""Frozen, validated scene configuration: sensor, pointing, motion, noise.

Every field carries its unit in its name. Values are checked when an object is built, and a
bad value raises ``ValueError`` naming the parameter, the rule, the unit and the value.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from ._camera import AXES, RowTiming, parse_axis
from ._errors import ConfigError

__all__ = ["DISTORTION_KEYS", "Sensor", "Pointing", "Motion", "Noise", "Gyro", "Scene",
           "ConfigError", "OMEGA_SOURCES"]


#: widest field (deg, along the larger side) a scene may have: the catalogue query's limit
MAX_FOV_DEG = 170.0
#: most the camera may turn during one frame's read-out (deg): the star field is queried that
#: far beyond the field of view (the catalogue query's margin limit is 90 deg)
MAX_TURN_DEG = 60.0
#: most pixels a frame may have (8192 x 8192): a float64 frame is then 512 MiB, and a sweep
#: holds several (clean, noisy, restored, references) at once
MAX_FRAME_PX = 8192 * 8192
#: most ADC bits: the noise model tabulates the output distribution over every DN code
#: (2^adc_bits of them per dark class; 2^32 would be 32 GiB a class)
MAX_ADC_BITS = 16
#: largest defocus blur radius (px): the disk's PSF table is 8x oversampled with 8^2 coverage
#: samples a cell, ~(128 (R + 0.5))^2 x 9 bytes: 270 MB at 40 px
MAX_BLUR_RADIUS_PX = 40.0
#: largest Gaussian PSF sigma (px): its tables and per-star windows grow as sigma^2
MAX_PSF_SIGMA_PX = 40.0


_MIN_MAGNITUDE = 1e-12
_MAX_MAGNITUDE = 1e15


def _num(obj, name: str, unit: str, *, gt=None, ge=None, le=None, lt=None, integer=False):
    value = getattr(obj, name)
    u = f" {unit}" if unit else ""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        msg = f"{name} must be a number ({unit or 'dimensionless'}), got {value!r}"
        raise ConfigError(msg)
    if not math.isfinite(float(value)):
        msg = f"{name} must be finite{u}, got {value!r}"
        raise ConfigError(msg)
    if not (value == 0 or _MIN_MAGNITUDE <= abs(float(value)) <= _MAX_MAGNITUDE):
        # One range for every physical number of a scene, in the unit its name states:
        # beyond it the models overflow or divide by ~0 (1e300 e-/s, a 1e-320 mm aperture).
        msg = (f"{name} must be 0 or between {_MIN_MAGNITUDE:g} and {_MAX_MAGNITUDE:g} in "
               f"magnitude{u}, got {value!r}")
        raise ConfigError(msg)
    if integer and float(value) != int(value):
        msg = f"{name} must be a whole number{u}, got {value!r}"
        raise ConfigError(msg)
    for op, bound, ok in (
        (">", gt, lambda v, b: v > b),
        (">=", ge, lambda v, b: v >= b),
        ("<=", le, lambda v, b: v <= b),
        ("<", lt, lambda v, b: v < b),
    ):
        if bound is not None and not ok(float(value), bound):
            msg = f"{name} must be {op} {bound}{u}, got {value!r}"
            raise ConfigError(msg)
    object.__setattr__(obj, name, int(value) if integer else float(value))


def _curve(obj, name_nm: str, name: str, what: str) -> None:
    """A tabulated spectral curve: wavelengths (nm) increasing, values within [0, 1]."""
    lam, val = getattr(obj, name_nm), getattr(obj, name)
    try:
        lam = tuple(float(x) for x in lam)
        val = tuple(float(x) for x in val)
    except (TypeError, ValueError):
        msg = f"{name_nm} and {name} must be lists of numbers (nm; dimensionless)"
        raise ConfigError(msg) from None
    if len(lam) != len(val):
        msg = (f"{name} must have one value per wavelength of {name_nm}: got {len(val)} "
               f"values for {len(lam)} wavelengths")
        raise ConfigError(msg)
    if lam and (len(lam) < 2 or np.any(np.diff(lam) <= 0) or lam[0] <= 0
                or not all(map(math.isfinite, lam))):
        msg = f"{name_nm} must be >= 2 increasing positive wavelengths in nm, got {list(lam)}"
        raise ConfigError(msg)
    for x, v in zip(lam, val, strict=True):
        if not (math.isfinite(v) and 0.0 <= v <= 1.0):
            msg = f"{name} ({what}) must be within [0, 1] (dimensionless), got {v} at {x} nm"
            raise ConfigError(msg)
    object.__setattr__(obj, name_nm, lam)
    object.__setattr__(obj, name, val)


DISTORTION_KEYS = ("distortion_k1", "distortion_k2", "distortion_p1", "distortion_p2")
"""Scene keys of the Brown-Conrady lens distortion (``[sensor]``): radial k1, k2 and tangential
p1, p2 (OpenCV convention, dimensionless).
"""
#: the distorted field that must be covered one-to-one, in units of the frame's corner radius
_DISTORTION_COVER = 1.25
_DISTORTION_ANGLES = 72
_DISTORTION_STEP = 1.0 / 256  # radial step of the check, in units of the corner radius


def _distortion_reach(sensor) -> tuple[float, float | None, float]:
    """(undistorted radius covering the field, first radius with a Jacobian <= 0 or None,
    the frame's corner radius), all normalised, for ``Sensor`` distortion checks: marches the
    undistorted radius outwards on 72 directions until every direction's image lies beyond
    1.25 x the corner radius (Brown-Conrady forward map and its Jacobian, scenes notes)."""
    k1, k2, p1, p2 = (float(getattr(sensor, k)) for k in DISTORTION_KEYS)
    corner = math.hypot(sensor.width_px / 2.0, sensor.height_px / 2.0) / (
        sensor.focal_length_mm * 1000.0 / sensor.pixel_pitch_um)
    if not (k1 or k2 or p1 or p2):
        return corner, None, corner
    th = np.linspace(0.0, 2.0 * math.pi, _DISTORTION_ANGLES, endpoint=False)
    c, s = np.cos(th), np.sin(th)
    step = _DISTORTION_STEP * corner
    r = 0.0
    # a radius that gets nowhere (a map whose image stays inside the field) stops at 20 corners
    while r < 20.0 * corner:
        r += step
        x, y = r * c, r * s
        r2 = r * r
        radial = 1.0 + r2 * (k1 + k2 * r2)
        drad = 2.0 * k1 + 4.0 * k2 * r2
        a = radial + x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x
        b = x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
        d = radial + y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x
        if np.any(a * d - b * b <= 0.0):
            return r, r, corner
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        if np.all(np.hypot(xd, yd) >= _DISTORTION_COVER * corner):
            return r, None, corner
    return r, r, corner


READOUTS = ("global", "rolling")
READOUT_DIRECTIONS = ("down", "up")

# The paper's Table 1 prints a 20 deg field, but 1024 px x 15 um at f = 54.646 mm subtends
# 2 atan(7.68 mm / 54.646 mm) = 16.0 deg. We derive the field from the focal length and pitch;
# a config that states both a field and a focal length must make them agree to this tolerance.
FOV_TOLERANCE_DEG = 0.05
"""How far a stated field of view may differ from the one the focal length and pixel pitch give,
deg (the field is derived from them).
"""


@dataclass(frozen=True)
class Sensor(RowTiming):
    """Detector, optics and read-out of a star sensor.

    Radiometry (``electrons_for_mag``): photons at the aperture from a V = 0 star,
    ``zero_point_ph_s_cm2``, scaled by 10^(-0.4 V), times aperture area, optics transmission,
    QE and exposure.
    """

    width_px: int = 1024
    height_px: int = 1024
    pixel_pitch_um: float = 15.0
    focal_length_mm: float = 54.646
    aperture_mm: float = 40.0
    exposure_s: float = 0.2
    psf_kind: str = "gaussian"  # gaussian | pillbox | gauss_pillbox | airy | airy_pillbox | table
    psf_sigma_px: float = 1.0
    defocus_um: float = 0.0  # sensor offset from focus, for the pillbox (thin-lens) PSF
    # Wavelength of the diffraction PSFs (psf_kind airy, airy_pillbox; sim/optics/_airy.py):
    # 550 nm, the V band's effective wavelength (the zero point's 5448 A, Bessell 1998) and
    # the peak of the sensor's QE curve (550-600 nm); one wavelength, not a spectrum.
    psf_wavelength_nm: float = 550.0
    # The optics that image a star: "psf" (the psf_kind model above) or "lens:<name>", a
    # traced prescription of scenes/lenses/<name>.toml: Mitsuba traces its glass, the analytic
    # renderer images through its PSF atlas (sim/renderers/_lens_atlas.py).
    optics: str = "psf"
    # Traced lens only: None images each star's spectrum in bands (blackbody at its B-V x QE x
    # transmission); a wavelength (nm) images that one wavelength (checks).
    wavelength_nm: float | None = None
    qe: float = 0.25
    optics_transmission: float = 0.8
    zero_point_ph_s_cm2: float = 3.0e6
    full_well_e: float = 135_000.0
    adc_bits: int = 10
    # Conversion gain: stated (e-/DN), or None to derive it from the full well, the ADC range
    # and the programmable analog gain (``conversion_gain_e_per_dn``).
    gain_e_per_dn: float | None = None
    analog_gain: float = 1.0
    bias_dn: float = 0.0
    # Fractional signal deficit at full well of a quadratic compression e (1 - b e / FW).
    nonlinearity_frac: float = 0.0
    read_noise_e: float = 47.0
    dark_current_e_s: float = 3227.0
    dsnu_e_s: float = 390.0
    # [A] the dark current doubles every this many degrees C (silicon near room temperature:
    # 5-8 C); scales a master dark taken at another temperature (Noise.dark_cal_delta_c)
    dark_doubling_c: float = 6.5
    prnu_frac: float = 0.01
    # Hot pixels: this fraction of the pixels has a dark current of at least
    # hot_pixel_min_factor x the mean, Pareto distributed above it with this tail index.
    hot_pixel_fraction: float = 0.0
    hot_pixel_min_factor: float = 10.0
    hot_pixel_pareto_index: float = 1.5
    # Random-telegraph (RTS) pixels: this fraction of the pixels adds rts_amplitude_e_s of
    # dark current in the frames where it is in its high state (probability 1/2 a frame).
    rts_pixel_fraction: float = 0.0
    rts_amplitude_e_s: float = 0.0
    # Cosmic rays: particle flux through the array (0 = off), sensitive depth and the charge
    # a minimum-ionising particle frees per um of silicon path.
    cosmic_rate_cm2_s: float = 0.0
    cosmic_depth_um: float = 5.0
    cosmic_e_per_um: float = 80.0
    sky_background_e_s: float = 0.0
    # Stray light as a linear ramp across the frame, e-/s per px from the frame centre.
    sky_gradient_x_e_s_px: float = 0.0
    sky_gradient_y_e_s_px: float = 0.0
    # Spectral response for star colour (sim's colour factor); empty tuples: colour-blind.
    qe_curve_nm: tuple = ()
    qe_curve: tuple = ()
    transmission_curve_nm: tuple = ()
    transmission_curve: tuple = ()
    default_bv_mag: float = 0.0
    dynamic_range_deg_s: float = 2.0
    fov_deg: float | None = None  # optional; if given it must agree with the focal length
    # Read-out: "global" (every row integrates over [0, T]) or "rolling" (row i integrates
    # over [t_i, t_i + T], t_i = i x line time from the first row read, row 0 for "down",
    # row H - 1 for "up"). The line time's default is the STAR1000's (scenes/star1000.toml).
    readout: str = "global"
    line_time_us: float = 88.0
    readout_direction: str = "down"
    # Lens distortion, Brown-Conrady (Brown 1966; the OpenCV convention), dimensionless, on
    # the normalised image coordinates (x, y) = (X/Z, Y/Z) of the pinhole, r^2 = x^2 + y^2:
    #   x_d = x (1 + k1 r^2 + k2 r^4) + 2 p1 x y + p2 (r^2 + 2 x^2)
    #   y_d = y (1 + k1 r^2 + k2 r^4) + p1 (r^2 + 2 y^2) + 2 p2 x y
    # and the pixel is (cx + f_px x_d, cy + f_px y_d). Radial k1, k2 (k1 < 0 barrel, > 0
    # pincushion), tangential (decentering) p1, p2. All 0: the ideal pinhole.
    distortion_k1: float = 0.0
    distortion_k2: float = 0.0
    distortion_p1: float = 0.0
    distortion_p2: float = 0.0

    def __post_init__(self):
        _num(self, "width_px", "px", ge=8, integer=True)
        _num(self, "height_px", "px", ge=8, integer=True)
        if self.width_px * self.height_px > MAX_FRAME_PX:
            n = self.width_px * self.height_px
            msg = (f"width_px x height_px must be <= {MAX_FRAME_PX} px (8192 x 8192: a float64 "
                   f"frame is then 0.5 GiB, and a run holds several), got {self.width_px} x "
                   f"{self.height_px} = {n} px ({n * 8 / 2**30:.1f} GiB a float64 frame)")
            raise ConfigError(msg)
        _num(self, "pixel_pitch_um", "um", gt=0)
        _num(self, "focal_length_mm", "mm", gt=0)
        _num(self, "aperture_mm", "mm", gt=0)
        _num(self, "exposure_s", "s", gt=0)
        kinds = ("airy", "airy_pillbox", "gauss_pillbox", "gaussian", "pillbox", "table")
        if self.psf_kind not in kinds:
            msg = f"psf_kind must be one of {sorted(kinds)}, got {self.psf_kind!r}"
            raise ConfigError(msg)
        _num(self, "psf_sigma_px", "px", ge=0, le=MAX_PSF_SIGMA_PX)
        if self.psf_kind in ("gaussian", "gauss_pillbox") and self.psf_sigma_px <= 0:
            msg = (f"psf_sigma_px must be > 0 px for psf_kind={self.psf_kind!r}, "
                   f"got {self.psf_sigma_px}")
            raise ConfigError(msg)
        _num(self, "defocus_um", "um", ge=0)
        if self.psf_kind in ("pillbox", "gauss_pillbox", "airy_pillbox") and self.defocus_um <= 0:
            msg = f"defocus_um must be > 0 um for psf_kind={self.psf_kind!r}, got {self.defocus_um}"
            raise ConfigError(msg)
        if self.defocus_um > 0 and self.pillbox_radius_px > MAX_BLUR_RADIUS_PX:
            # the largest defocus this optics allows: R = (D/2) d / (f + d) / pitch
            r_mm = MAX_BLUR_RADIUS_PX * self.pixel_pitch_um * 1e-3
            d_max = (r_mm * self.focal_length_mm / (self.aperture_mm / 2.0 - r_mm) * 1e3
                     if self.aperture_mm / 2.0 > r_mm else math.inf)
            msg = (f"defocus_um must give a blur radius <= {MAX_BLUR_RADIUS_PX:g} px (the PSF "
                   f"table's memory; here defocus_um <= {d_max:.6g} um), got "
                   f"{self.defocus_um} um (blur radius {self.pillbox_radius_px:.4g} px)")
            raise ConfigError(msg)
        if self.psf_kind == "airy" and self.defocus_um != 0:
            msg = (f"defocus_um must be 0 um for psf_kind='airy' (in focus; 'airy_pillbox' adds "
                   f"the defocus disk), got {self.defocus_um}")
            raise ConfigError(msg)
        # UV to thermal IR: beyond, the diffraction tables get degenerate or huge
        _num(self, "psf_wavelength_nm", "nm", ge=100, le=20000)
        self._check_optics()
        if self.wavelength_nm is not None:  # the glass catalogues' Sellmeier range
            _num(self, "wavelength_nm", "nm", ge=200, le=2500)
        _num(self, "qe", "", gt=0, le=1)
        _num(self, "optics_transmission", "", gt=0, le=1)
        _num(self, "zero_point_ph_s_cm2", "photons/s/cm^2", gt=0)
        _num(self, "full_well_e", "e-", gt=0)
        _num(self, "adc_bits", "bits", ge=1, le=MAX_ADC_BITS, integer=True)
        if self.gain_e_per_dn is not None:
            _num(self, "gain_e_per_dn", "e-/DN", gt=0)
        _num(self, "analog_gain", "", gt=0)
        _num(self, "bias_dn", "DN", ge=0)
        if self.bias_dn >= self.adc_max_dn:
            msg = (f"bias_dn must be < the ADC range's top, 2^adc_bits - 1 = {self.adc_max_dn} DN, "
                   f"got {self.bias_dn} DN")
            raise ConfigError(msg)
        _num(self, "nonlinearity_frac", "", ge=0, le=0.5)
        _num(self, "read_noise_e", "e-", ge=0)
        _num(self, "dark_current_e_s", "e-/s", ge=0)
        _num(self, "dsnu_e_s", "e-/s", ge=0)
        _num(self, "dark_doubling_c", "C", gt=0)
        _num(self, "prnu_frac", "", ge=0, lt=1)
        _num(self, "hot_pixel_fraction", "", ge=0, le=0.1)
        _num(self, "hot_pixel_min_factor", "x mean dark current", ge=1)
        _num(self, "hot_pixel_pareto_index", "", gt=0)
        _num(self, "rts_pixel_fraction", "", ge=0, le=0.1)
        _num(self, "rts_amplitude_e_s", "e-/s", ge=0)
        _num(self, "cosmic_rate_cm2_s", "particles/cm^2/s", ge=0)
        _num(self, "cosmic_depth_um", "um", gt=0)
        _num(self, "cosmic_e_per_um", "e-/um", ge=0)
        _num(self, "sky_background_e_s", "e-/s", ge=0)
        _num(self, "sky_gradient_x_e_s_px", "e-/s/px")
        _num(self, "sky_gradient_y_e_s_px", "e-/s/px")
        # A background (dark signal + sky at the frame's brightest corner) that alone fills
        # the full well leaves no room for a star: refuse it rather than image nothing (and
        # rather than build noise tables for billions of electrons).
        corner_e_s = (self.sky_background_e_s + abs(self.sky_gradient_x_e_s_px) * self.width_px
                      / 2 + abs(self.sky_gradient_y_e_s_px) * self.height_px / 2)
        background_e = (self.dark_current_e_s + corner_e_s) * self.exposure_s
        if background_e > self.full_well_e:
            msg = (f"the background signal (dark_current_e_s + sky_background_e_s + "
                   f"|sky_gradient_x_e_s_px| width_px/2 + |sky_gradient_y_e_s_px| height_px/2) "
                   f"x exposure_s = {background_e:.4g} e- must not exceed full_well_e = "
                   f"{self.full_well_e:g} e-: nothing but the background would be imaged")
            raise ConfigError(msg)
        for nm, val, what in (("qe_curve_nm", "qe_curve", "quantum efficiency"),
                              ("transmission_curve_nm", "transmission_curve",
                               "optics transmission")):
            _curve(self, nm, val, what)
        from ._colour import check_bv

        _num(self, "default_bv_mag", "mag")
        check_bv(self.default_bv_mag, "default_bv_mag")
        _num(self, "dynamic_range_deg_s", "deg/s", gt=0)
        if self.readout not in READOUTS:
            msg = f"readout must be one of {sorted(READOUTS)}, got {self.readout!r}"
            raise ConfigError(msg)
        _num(self, "line_time_us", "us", ge=0)
        # a global shutter reads no line times: the rule binds only the rolling read-out
        if self.readout == "rolling" and self.line_time_us * 1e-6 * (self.height_px - 1) > 10.0:
            msg = (f"line_time_us must read the frame in <= 10 s: {self.height_px} rows x "
                   f"line_time_us, got {self.line_time_us} us")
            raise ConfigError(msg)
        if self.readout_direction not in READOUT_DIRECTIONS:
            msg = (f"readout_direction must be one of {sorted(READOUT_DIRECTIONS)}, "
                   f"got {self.readout_direction!r}")
            raise ConfigError(msg)
        # The catalogue query's square field must stay inside the tangent plane: its half
        # diagonal atan(tan(fov/2) sqrt 2) below 89 deg, i.e. a field of at most ~178 deg along
        # the larger side; starbench takes 170 deg (room for the trail and PSF margins). The
        # same rule for `scene info` and `render`.
        widest = max(self.derived_fov_deg, self.derived_fov_y_deg)
        if widest > MAX_FOV_DEG:
            msg = (f"the field 2 atan(max(width_px, height_px) x pixel_pitch_um / (2 "
                   f"focal_length_mm)) must be <= {MAX_FOV_DEG} deg, got {widest:.3f} deg "
                   f"({self.width_px} x {self.height_px} px of {self.pixel_pitch_um} um at "
                   f"{self.focal_length_mm} mm)")
            raise ConfigError(msg)
        for name in DISTORTION_KEYS:
            _num(self, name, "dimensionless")
        self._check_distortion()
        if self.fov_deg is not None:
            _num(self, "fov_deg", "deg", gt=0, lt=180)
            derived = self.derived_fov_deg
            if abs(self.fov_deg - derived) > FOV_TOLERANCE_DEG:
                msg = (
                    f"fov_deg must agree with the focal length and pitch to "
                    f"{FOV_TOLERANCE_DEG} deg: 2 atan({self.width_px} px x {self.pixel_pitch_um} um"
                    f" / (2 x {self.focal_length_mm} mm)) = {derived:.3f} deg, got "
                    f"{self.fov_deg} deg (omit fov_deg to derive it)"
                )
                raise ConfigError(msg)

    def _check_optics(self) -> None:
        optics = self.optics
        if optics == "psf":
            return
        from ._lens import lens_names

        names = lens_names()
        if not (isinstance(optics, str) and (optics == "psf" or (
                optics.startswith("lens:") and optics[len("lens:"):] in names))):
            valid = ["psf", *(f"lens:{n}" for n in names)]
            msg = f"optics must be one of {valid}, got {optics!r}"
            raise ConfigError(msg)

    @property
    def lens(self):
        """The traced prescription (:class:`~starbench.scenes.Lens`) of ``optics =
        "lens:<name>"``, else None."""
        if self.optics == "psf":
            return None
        from ._lens import shipped_lens

        return shipped_lens(self.optics[len("lens:"):])

    @property
    def has_distortion(self) -> bool:
        return any(getattr(self, k) != 0.0 for k in DISTORTION_KEYS)

    @property
    def distortion_field_radius(self) -> float:
        """Normalised radius (|(x, y)| of the pinhole, dimensionless) up to which the
        distortion must be one-to-one: the undistorted radius whose image reaches 1.25 x the
        frame's corner radius hypot(W/2, H/2) / f_px in every direction (the corner radius
        itself without distortion)."""
        return _distortion_reach(self)[0]

    def _check_distortion(self) -> None:
        """The Brown-Conrady map must be one-to-one over the field (its Jacobian determinant
        > 0 over the undistorted disk whose image covers 1.25 x the frame's corner radius)."""
        if not self.has_distortion:
            return
        _, bad_r, corner = _distortion_reach(self)
        if bad_r is not None:
            vals = ", ".join(f"{k} = {getattr(self, k)}" for k in DISTORTION_KEYS)
            msg = (f"the lens distortion ({vals}, dimensionless) must be one-to-one over the "
                   f"field: the Jacobian determinant of the Brown-Conrady map must be > 0 out "
                   f"to the radius whose image covers 1.25 x the frame corner (normalised "
                   f"radius {corner:.4g}), but it is <= 0 at normalised radius {bad_r:.4g}")
            raise ConfigError(msg)

    @property
    def line_time_s(self) -> float:
        """Row-to-row delay of the read-out in s: 0 for a global shutter."""
        return self.line_time_us * 1e-6 if self.readout == "rolling" else 0.0

    @property
    def readout_span_s(self) -> float:
        """From the first row's reset to the last row's read: T + (H - 1) x line time."""
        return self.exposure_s + (self.height_px - 1) * self.line_time_s

    @property
    def reference_time_s(self) -> float:
        """The frame's reference instant (mid-frame): the middle of the read-out span,
        T / 2 for a global shutter; the attitude solved from a frame is the one at it."""
        return 0.5 * self.readout_span_s

    @property
    def focal_length_px(self) -> float:
        return self.focal_length_mm * 1000.0 / self.pixel_pitch_um

    @property
    def derived_fov_deg(self) -> float:
        """Full field along the width: 2 atan(W p / 2 f)."""
        half = self.width_px * self.pixel_pitch_um * 1e-3 / 2.0
        return math.degrees(2.0 * math.atan(half / self.focal_length_mm))

    @property
    def derived_fov_y_deg(self) -> float:
        half = self.height_px * self.pixel_pitch_um * 1e-3 / 2.0
        return math.degrees(2.0 * math.atan(half / self.focal_length_mm))

    @property
    def adc_max_dn(self) -> int:
        return 2 ** self.adc_bits - 1

    @property
    def conversion_gain_e_per_dn(self) -> float:
        """e- per DN: the stated ``gain_e_per_dn``, or derived: at analog gain 1 the full well
        spans the ADC's whole code range, FW / (2^bits - 1); analog gain G divides it by G."""
        if self.gain_e_per_dn is not None:
            return float(self.gain_e_per_dn)
        return self.full_well_e / (self.analog_gain * self.adc_max_dn)

    @property
    def area_cm2(self) -> float:
        """Active area of the array, cm^2."""
        return self.width_px * self.height_px * (self.pixel_pitch_um * 1e-4) ** 2

    @property
    def pillbox_radius_px(self) -> float:
        """Defocus blur-circle radius: (D/2) * defocus / (f + defocus) (thin lens, similar
        triangles between the exit pupil and the displaced sensor), in pixels."""
        d = self.defocus_um * 1e-3
        return (self.aperture_mm / 2.0) * d / (self.focal_length_mm + d) * 1e3 / self.pixel_pitch_um

    def electrons_for_mag(self, v_mag, bv_mag=None, *, colour: bool = True):
        """Mean signal electrons collected from a star of V magnitude over the exposure.

        The zero point is an A0V star's (B-V = 0); a star of another colour gets the colour
        factor of its blackbody spectrum through the sensor's spectral curves (1 at B-V = 0, and
        everywhere when the sensor has no spectral curves or ``colour`` is False).

        Parameters
        ----------
        v_mag : float or array_like
            Johnson V magnitude.
        bv_mag : float or array_like, optional
            B-V colour, mag; None or NaN: ``default_bv_mag``.
        colour : bool
            Apply the colour factor.

        Returns
        -------
        numpy.ndarray
            e- per star.
        """
        from ._colour import colour_factor

        area_cm2 = math.pi * (self.aperture_mm / 20.0) ** 2
        rate = self.zero_point_ph_s_cm2 * 10.0 ** (-0.4 * np.asarray(v_mag, dtype=float))
        e = rate * area_cm2 * self.optics_transmission * self.qe * self.exposure_s
        if not colour or (not self.qe_curve and not self.transmission_curve):
            return e
        bv = np.full(np.shape(v_mag), self.default_bv_mag) if bv_mag is None else np.where(
            np.isnan(np.asarray(bv_mag, dtype=float)), self.default_bv_mag,
            np.asarray(bv_mag, dtype=float))
        return e * colour_factor(bv, self)


@dataclass(frozen=True)
class Pointing:
    """Boresight (ICRS) and roll at the start of the exposure."""

    ra_deg: float = 150.0
    dec_deg: float = 15.0
    roll_deg: float = 0.0
    epoch_yr: float = 2000.0

    def __post_init__(self):
        _num(self, "ra_deg", "deg", ge=-360.0, le=360.0)
        _num(self, "dec_deg", "deg", ge=-90.0, le=90.0)
        _num(self, "roll_deg", "deg", ge=-360.0, le=360.0)
        _num(self, "epoch_yr", "yr", ge=1000.0, le=3000.0)


@dataclass(frozen=True)
class Motion:
    """Constant angular velocity of the sensor over the exposure, in the sensor frame.

    ``axis='z'`` is roll about the boresight (the paper's Sec. 4.1); 'x' and 'y' are
    cross-boresight; any unit vector is allowed.
    """

    omega_deg_s: float = 0.0
    axis: tuple[float, float, float] | str = "z"

    def __post_init__(self):
        _num(self, "omega_deg_s", "deg/s", ge=-3600.0, le=3600.0)
        object.__setattr__(self, "axis", parse_axis(self.axis))

    @property
    def omega_rad_s(self) -> np.ndarray:
        """Angular-velocity vector in the sensor frame, rad/s."""
        return np.radians(self.omega_deg_s) * np.asarray(self.axis)

    @property
    def axis_name(self) -> str:
        for k, v in AXES.items():
            if self.axis == v:
                return k
        return ",".join(f"{c:.6g}" for c in self.axis)


NOISE_MODES = ("none", "paper", "physical")
"""Noise models a scene takes: none, the paper's additive Gaussian (``sigma_dn``), or the
physical sensor model.
"""


@dataclass(frozen=True)
class Noise:
    """Which noise is added to the clean frame, and the seeds of its fixed patterns.

    ``mode='physical'``: shot (Poisson on signal + sky), dark current (Poisson) with DSNU,
    PRNU, read noise, gain, bias, ADC quantisation and saturation; each term can be switched
    off. ``mode='paper'``: the paper's Sec. 5.1 experiment, additive Gaussian noise of
    ``sigma_dn`` on the clean frame in ADC units, clipped to the ADC range (the paper does not
    state its sigma's unit; we read it as 10-bit DN, the STAR1000's ADC). ``mode='none'``:
    the clean frame converted to DN.
    """

    mode: str = "physical"
    sigma_dn: float = 80.0
    # e-/DN of the paper mode's frames: signal / gain + N(0, sigma_dn) (Table 2's setting,
    # chosen so that a V = 6.95 star peaks near 5.5 x sigma = 80 DN; not the sensor's gain)
    paper_gain_e_per_dn: float = 0.7
    shot: bool = True
    dark: bool = True
    dsnu: bool = True
    prnu: bool = True
    read: bool = True
    quantize: bool = True
    saturate: bool = True
    # The read-out chain's black-level clamp subtracts the mean dark signal (dark current x
    # exposure, as read on optically black reference pixels) before the ADC, as star-sensor
    # electronics do; its shot noise, the DSNU pattern and hot pixels remain.
    dark_clamp: bool = True
    sensor_seed: int = 0
    # The master dark of the calibration (starbench.sim.master_dark): taken this many degrees C
    # warmer than the frame (negative: cooler) and with this exposure (0: the frame's); with
    # dark_cal_scaled its dark signal is scaled to the frame's by the sensor's doubling
    # temperature and the exposure ratio (as on board), else subtracted as it is
    dark_cal_delta_c: float = 0.0
    dark_cal_exposure_s: float = 0.0
    dark_cal_scaled: bool = True

    def __post_init__(self):
        if self.mode not in NOISE_MODES:
            msg = f"noise mode must be one of {sorted(NOISE_MODES)}, got {self.mode!r}"
            raise ConfigError(msg)
        _num(self, "sigma_dn", "DN", ge=0)
        _num(self, "paper_gain_e_per_dn", "e-/DN", gt=0)
        _num(self, "sensor_seed", "", ge=0, integer=True)
        _num(self, "dark_cal_delta_c", "C", ge=-100.0, le=100.0)
        _num(self, "dark_cal_exposure_s", "s", ge=0)
        for flag in ("shot", "dark", "dsnu", "prnu", "read", "quantize", "saturate",
                     "dark_clamp", "dark_cal_scaled"):
            if not isinstance(getattr(self, flag), bool):
                msg = f"{flag} must be true or false, got {getattr(self, flag)!r}"
                raise ConfigError(msg)


OMEGA_SOURCES = ("truth", "gyro")
"""Where the processing's angular rate comes from: the truth, or the gyro model (``[gyro]``)."""


@dataclass(frozen=True)
class Gyro:
    """Where the processing's angular rate comes from (``[gyro]`` scene keys).

    ``omega_source='truth'``: the restoration is given the true rate. ``'gyro'``: a rate
    gyro's reading of it (sim/tracks/_gyro.py: omega_meas = M (omega + b) + n), with a bias of
    ``gyro_bias_deg_s`` in a direction drawn per frame, white rate noise averaged over the
    exposure of ``gyro_noise_deg_s`` rms per axis, and an axis misalignment of
    ``gyro_misalignment_deg``. The rendered frame never depends on these keys.
    """

    omega_source: str = "truth"
    gyro_bias_deg_s: float = 0.0
    gyro_noise_deg_s: float = 0.0
    gyro_misalignment_deg: float = 0.0

    def __post_init__(self):
        if self.omega_source not in OMEGA_SOURCES:
            msg = (f"omega_source must be one of {list(OMEGA_SOURCES)}, got "
                   f"{self.omega_source!r}")
            raise ConfigError(msg)
        _num(self, "gyro_bias_deg_s", "deg/s", ge=0, le=3600.0)
        _num(self, "gyro_noise_deg_s", "deg/s", ge=0, le=3600.0)
        _num(self, "gyro_misalignment_deg", "deg", ge=0, le=180.0)
        errors = {k: getattr(self, k) for k in ("gyro_bias_deg_s", "gyro_noise_deg_s",
                                                 "gyro_misalignment_deg") if getattr(self, k)}
        if errors and self.omega_source != "gyro":
            msg = (f"gyro errors {errors} are used only with omega_source = 'gyro', got "
                   f"omega_source = {self.omega_source!r}")
            raise ConfigError(msg)


@dataclass(frozen=True)
class Scene:
    """Everything needed to render one frame; immutable, hashable, serialisable."""

    name: str = "custom"
    sensor: Sensor = field(default_factory=Sensor)
    pointing: Pointing = field(default_factory=Pointing)
    motion: Motion = field(default_factory=Motion)
    noise: Noise = field(default_factory=Noise)
    gyro: Gyro = field(default_factory=Gyro)
    mag_limit: float = 6.95
    notes: str = ""

    def __post_init__(self):
        _num(self, "mag_limit", "mag", ge=-2.0, le=20.0)
        for key, typ in (("name", str), ("notes", str), ("sensor", Sensor),
                         ("pointing", Pointing), ("motion", Motion), ("noise", Noise),
                         ("gyro", Gyro)):
            if not isinstance(getattr(self, key), typ):
                msg = (f"{key} must be a {typ.__name__}, got {getattr(self, key)!r} "
                       f"({type(getattr(self, key)).__name__})")
                raise ConfigError(msg)
        turn = abs(self.motion.omega_deg_s) * self.sensor.readout_span_s
        if turn > MAX_TURN_DEG:
            msg = (f"omega_deg_s x the read-out ({self.sensor.readout_span_s:g} s: exposure_s"
                   f"{' + rows x line_time_us' if self.sensor.readout == 'rolling' else ''}) "
                   f"must turn the camera by <= {MAX_TURN_DEG:g} deg during one frame, got "
                   f"{self.motion.omega_deg_s} deg/s x {self.sensor.readout_span_s:g} s = "
                   f"{turn:.6g} deg")
            raise ConfigError(msg)

    @property
    def camera(self):
        """The sensor as processing sees it (:class:`~starbench.scenes.Camera`): size, focal
        length, principal point at the frame centre, lens distortion, read-out timing. A
        traced lens (``optics = "lens:<name>"``) brings its own distortion, the map from the
        pinhole image to the light centroid (:class:`~starbench.scenes.RadialDistortion`,
        ``starbench.sim.lens_distortion``), and its local PSF (:class:`~starbench.scenes.PSFGrid`,
        ``starbench.sim.lens_psf``)."""
        from ._camera import BrownConrady, Camera

        s = self.sensor
        dist = psf = None
        if s.lens is not None:
            # a traced lens: its distortion is the trace's (the light centroid's image,
            # starbench.sim.lens_distortion), derived data of this scene
            from starbench.sim import lens_distortion, lens_psf

            dist = lens_distortion(s)
            psf = lens_psf(s)
        elif s.has_distortion:
            dist = BrownConrady(s.distortion_k1, s.distortion_k2, s.distortion_p1,
                                s.distortion_p2, valid_radius=s.distortion_field_radius)
        return Camera(s.width_px, s.height_px, s.focal_length_px, dist,
                      pixel_pitch_um=s.pixel_pitch_um, exposure_s=s.exposure_s,
                      readout=s.readout, line_time_s=s.line_time_s,
                      readout_direction=s.readout_direction, psf_sigma_px=s.psf_sigma_px,
                      dynamic_range_deg_s=s.dynamic_range_deg_s, psf=psf)

    @property
    def rate(self):
        """The true angular rate of the scene's motion (:class:`~starbench.scenes.Rate`,
        rad/s, known exactly; a gyro's reading: ``starbench.sim.processing_rate``)."""
        from ._camera import Rate

        return Rate(self.motion.omega_rad_s)

    @property
    def gain_e_per_dn(self) -> float:
        """e- per DN of this scene's frames: the paper mode's ``paper_gain_e_per_dn``, else
        the sensor's conversion gain."""
        if self.noise.mode == "paper":
            return self.noise.paper_gain_e_per_dn
        return self.sensor.conversion_gain_e_per_dn

    def to_dict(self) -> dict:
        """The scene as nested plain dicts, one per section (what :func:`scene_to_toml` writes).

        Returns
        -------
        dict
        """
        d = dataclasses.asdict(self)
        d["motion"]["axis"] = list(self.motion.axis)
        return d

    def replace(self, **overrides) -> Scene:
        """A copy with fields replaced by name (``omega_deg_s=10``, ``sigma_dn=70``, ...).

        Parameters
        ----------
        **overrides
            Fields of Sensor, Pointing, Motion, Noise, Gyro and Scene by name; a name may also be
            written ``section.field`` (``noise.mode``).

        Returns
        -------
        Scene
            Validated as a new scene is.

        Raises
        ------
        ConfigError
            An unknown name or a value out of its rule.
        """
        sections = {"sensor": {}, "pointing": {}, "motion": {}, "noise": {}, "gyro": {}}
        top = {}
        index = field_index()
        for key, value in overrides.items():
            sec, _, name = key.rpartition(".")
            if not sec:
                if name in ("mag_limit", "name", "notes"):
                    top[name] = value
                    continue
                sec = index.get(name)
                if sec is None:
                    msg = f"unknown scene parameter {key!r}; valid: {sorted(valid_names())}"
                    raise ConfigError(msg)
            if sec not in sections or name not in {f.name for f in dataclasses.fields(
                    _SECTION_TYPES[sec])}:
                msg = f"unknown scene parameter {key!r}; valid: {sorted(valid_names())}"
                raise ConfigError(msg)
            sections[sec][name] = value
        kw = {s: dataclasses.replace(getattr(self, s), **v) for s, v in sections.items() if v}
        return dataclasses.replace(self, **kw, **top)


_SECTION_TYPES = {"sensor": Sensor, "pointing": Pointing, "motion": Motion, "noise": Noise,
                  "gyro": Gyro}


def field_index() -> dict[str, str]:
    """Where each scene field lives, for the names that are unique across sections (the
    override names of :func:`load_scene`).

    Returns
    -------
    dict
        Field name -> section (``"sensor"``, ``"motion"`` ...).
    """
    out: dict[str, str] = {}
    for sec, typ in _SECTION_TYPES.items():
        for f in dataclasses.fields(typ):
            out[f.name] = sec
    return out


def valid_names() -> list[str]:
    """Every name :func:`load_scene` and ``Scene.replace`` accept as an override.

    Returns
    -------
    list of str
        Sorted.
    """
    return sorted(set(field_index()) | {"mag_limit"})
