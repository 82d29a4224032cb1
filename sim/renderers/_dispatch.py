"""``render(scene, stars, renderer=...)``: the one entry point to both renderers. Its own module,
so that the Mitsuba renderer can build on the analytic one's helpers without an import cycle."""

from __future__ import annotations

from ._analytic import Frame, render_analytic
from ._choices import RENDERERS
from ._lens_atlas import render_lens

__all__ = ["render"]


def render(scene, stars=None, *, renderer: str = "analytic", catalog=None, seed: int | None = None,
           **analytic_options) -> Frame:
    """Render the clean frame (e-) and labels of ``scene``.

    Parameters
    ----------
    scene : starbench.scenes.Scene
    stars : pandas.DataFrame, optional
        Catalogue rows (``tyc_id, ra_deg, dec_deg, v_mag``); default: :func:`field_stars`.
    renderer : {'analytic', 'mitsuba'}
        The exact analytic renderer (:func:`~starbench.sim.render_analytic`, which takes
        ``analytic_options``: psf_table, psf_oversample, time_step_px; for ``optics =
        "lens:<name>"`` :func:`~starbench.sim.render_lens`, time_step_px) or Mitsuba 3
        (:mod:`starbench.sim.mitsuba`).
    catalog : optional
        Catalogue source for the default ``stars``.
    seed : int, optional
        Recorded in the metadata (the clean frame itself is deterministic).

    Returns
    -------
    Frame
        The clean signal (e-, float32), the labels (one row per star) and the metadata.
    """
    if renderer not in RENDERERS:
        msg = f"renderer must be one of {sorted(RENDERERS)}, got {renderer!r}"
        raise ValueError(msg)
    if renderer == "analytic":
        if scene.sensor.optics != "psf":  # a traced lens: its PSF atlas
            bad = sorted(set(analytic_options) - {"time_step_px"})
            if bad:
                msg = (f"optics={scene.sensor.optics!r} takes no {bad} (psf_table applies to "
                       "optics='psf')")
                raise ValueError(msg)
            return _mark_database(scene, render_lens(scene, stars, catalog=catalog, seed=seed,
                                                     **analytic_options))
        return _mark_database(scene, render_analytic(scene, stars, catalog=catalog, seed=seed,
                                                     **analytic_options))
    if analytic_options:
        msg = (f"renderer='mitsuba' takes no {sorted(analytic_options)} (analytic renderer "
               "options)")
        raise ValueError(msg)
    try:
        from ..mitsuba import render_mitsuba
    except ImportError as exc:
        msg = f"renderer='mitsuba' is not available: {exc}"
        raise ImportError(msg) from exc
    return _mark_database(scene, render_mitsuba(scene, stars, catalog=catalog, seed=seed))


def _mark_database(scene, frame: Frame) -> Frame:
    """The labels gain ``in_database``: the star is one the pattern database holds (V <
    ``scene.mag_limit``; the sky is rendered deeper, ``field_stars``' ``depth_mag``)."""
    lab = frame.labels
    lab["in_database"] = lab["v_mag"].to_numpy(float) < scene.mag_limit
    return frame
