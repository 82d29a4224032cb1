"""The one frame recipe: :func:`make_frame` renders a scene and draws its sensor noise.

Seed rule (one for every caller): the noise of a frame is drawn from
``numpy.random.default_rng(numpy.random.SeedSequence(seed))``, where ``seed`` is an int or a
tuple of ints that names the frame. The clean frame itself is deterministic. Callers name their
frames with tuples so that each one can be regenerated alone:

- ``starbench render --seed S``, Table 3, Fig. 10 and the rolling study: ``S`` (Fig. 10 and the
  rolling study: ``(S, run)``-style tuples, see their modules);
- sweeps (``eval run``): ``(seed, point, run)``;
- datasets and ``eval identify``: ``(seed, frame, 0)`` (stream 1 draws the random pointing,
  stream 3 the gyro);
- Table 2: ``seed`` with the spawn key (round(1e6 omega), round(1e6 sigma), run), so a subset
  of its grid reproduces the same frames.

``default_rng(int)`` and ``default_rng(SeedSequence(int))`` are the same generator, so an int
seed draws the same noise as ``default_rng(seed)`` (tests/test_fixed_reference.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

__all__ = ["FrameDraw", "make_frame", "noise_rng"]


@dataclass(frozen=True)
class FrameDraw:
    """One frame as a sensor would deliver it, with its truth.

    Attributes
    ----------
    scene : starbench.scenes.Scene
    frame : starbench.sim.Frame
        The clean frame (e-), the labels and the metadata.
    noisy_dn : numpy.ndarray
        The frame read out (DN): what processing gets.
    defects : pandas.DataFrame or None
        Hot pixels and cosmic-ray hits of this draw (``apply_noise(..., defects=True)``).
    seed : int or tuple of int
    """

    scene: object
    frame: object
    noisy_dn: np.ndarray
    defects: pd.DataFrame | None
    seed: object

    @property
    def labels(self) -> pd.DataFrame:
        """The frame's truth table (``frame.labels``)."""
        return self.frame.labels

    @property
    def clean_e(self) -> np.ndarray:
        """The clean frame, e- (``frame.clean_e``)."""
        return self.frame.clean_e


def _check_seed(seed):
    items = seed if isinstance(seed, tuple | list) else (seed,)
    if not items or not all(isinstance(s, int | np.integer) and not isinstance(s, bool)
                            and s >= 0 for s in items):
        msg = f"seed must be an int >= 0 or a tuple of them, got {seed!r}"
        raise ValueError(msg)
    return tuple(int(s) for s in items) if isinstance(seed, tuple | list) else int(seed)


def noise_rng(seed, *, spawn_key=()) -> np.random.Generator:
    """The noise generator of the frame named ``seed`` (the seed rule of the module notes).

    Parameters
    ----------
    seed : int or tuple of int
        Names the frame (non-negative integers).
    spawn_key : tuple of int
        ``SeedSequence``'s spawn key, for frames keyed by their parameter values.

    Returns
    -------
    numpy.random.Generator

    Raises
    ------
    ValueError
        ``seed`` is not a non-negative int or a tuple of them.
    """
    key = tuple(int(k) for k in spawn_key)
    return np.random.default_rng(np.random.SeedSequence(_check_seed(seed), spawn_key=key))


def make_frame(scene, seed=0, *, stars=None, renderer: str = "analytic", catalog=None,
               frame=None, spawn_key=()) -> FrameDraw:
    """Render ``scene`` and read it out with noise drawn by the one seed rule.

    Parameters
    ----------
    scene : starbench.scenes.Scene
    seed : int or tuple of int
        Names the frame's noise draw (module notes).
    stars : pandas.DataFrame, optional
        The catalogue stars to render; default the scene's field (``field_stars``).
    renderer : {'analytic', 'mitsuba'}
    catalog : optional
        Catalogue source for the default ``stars``.
    frame : starbench.sim.Frame, optional
        An already rendered clean frame of ``scene`` (a sweep renders once per point and
        draws several noise realisations); then only the noise is drawn.
    spawn_key : tuple of int
        ``SeedSequence``'s spawn key, for frames keyed by their parameter values (Table 2).

    Returns
    -------
    FrameDraw
    """
    from starbench.sim import apply_noise, field_stars, render

    seed = _check_seed(seed)
    if frame is None:
        if stars is None:
            stars = field_stars(scene, catalog=catalog)
        frame = render(scene, stars, renderer=renderer,
                       seed=seed if isinstance(seed, int) else None)
    noisy, defects = apply_noise(frame.clean_e, scene, noise_rng(seed, spawn_key=spawn_key),
                                 defects=True)
    return FrameDraw(scene=scene, frame=frame, noisy_dn=noisy, defects=defects, seed=seed)
