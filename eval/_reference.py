"""The noiseless frames a processed frame's PSNR is measured against.

A blurred or denoised frame is compared with the clean frame itself (``'mid'``: the same
trails, noise-free). A restored frame is compared with what a perfect restoration gives
(``'start'``): every star standing at its exposure-start position, holding the light of its
trail. On a global-shutter frame that is the static frame at t = 0 (the frame rendered with
omega = 0, as ``eval run`` has always used). On a rolling-shutter frame it is not: each star
is restored to where it was when *its own* rows opened (its label ``t_first_s``, up to
(H - 1) tau after t = 0) with the light of its own window, Phi T / (1 - v tau) along the
read-out, so the reference is :func:`starbench.sim.start_frame_e` of the frame's labels.

Convention: the reference star has the optics' static PSF. A rolling frame's rows also stretch
a star's image along the read-out by 1 / (1 - v_y tau) -- PSF included (row y integrates
PSF(y (1 - v_y tau) - y0 - v t) over its window), so the rolling image is the global one with
y scaled -- and the restoration kernel (the motion track alone, Eq. 12) does not undo that:
a perfectly restored rolling star is sigma / (1 - v tau) tall, 6 % more at 10 deg/s about x
(derived from the row integral, not measured on restored frames), which this reference counts
as residual blur.
"""

from __future__ import annotations

import numpy as np

__all__ = ["reference_frames_dn"]


def reference_frames_dn(frame, scene, *, static_e: np.ndarray | None = None) -> dict:
    """The two noiseless frames, in DN, that processed frames are scored against.

    ``'mid'`` is the clean frame itself (same trails, no noise): the reference of blurred
    and denoised frames. ``'start'`` is what a perfect restoration gives, each star at its
    exposure-start position with its trail's light: the reference of restored frames. Both
    go through :func:`starbench.eval.clean_dn` (bias in physical mode, clipped to the ADC).

    Parameters
    ----------
    frame : starbench.sim.Frame
        The rendered frame: its ``clean_e`` (e-) and ``labels``.
    scene : starbench.scenes.Scene
        The scene it was rendered from (sensor read-out, gain, bias, ADC).
    static_e : numpy.ndarray, optional
        The same frame rendered with omega = 0, e-; the global-shutter ``'start'``
        reference when given (so ``eval run``'s global numbers stay as they were). Without
        it, and always for a rolling read-out, ``'start'`` is built from the labels' start
        positions and electrons (:func:`starbench.sim.start_frame_e`).

    Returns
    -------
    dict
        ``{'mid': ndarray, 'start': ndarray}``, frames of the sensor's shape in DN.
    """
    from starbench.eval._score import clean_dn
    from starbench.sim import start_frame_e

    if scene.sensor.readout == "rolling" or static_e is None:
        start_e = start_frame_e(scene, frame.labels)
    else:
        start_e = static_e
    return {"mid": clean_dn(frame.clean_e, scene), "start": clean_dn(start_e, scene)}
