"""``starbench eval identify --dataset DIR``: every frame of a stored dataset identified and
scored (eval/_identify.py), the table written next to the frames."""

from __future__ import annotations

import pandas as pd

from starbench.eval._identify import (
    db_for_scene,
    default_method,
    identify_frame,
    summarise_identify,
)
from starbench.eval.sweep._dataset import load_dataset

__all__ = ["identify_dataset"]


def identify_dataset(path, *, method: str | None = None, catalog=None,
                     progress: bool = True) -> tuple[dict, pd.DataFrame]:
    """Identification metrics of every frame of a dataset (``starbench dataset generate``).

    Each frame's scene comes from its EXR metadata; frames are processed with ``method``
    (default: 'none' within the dynamic range, 'trail_matched' above), identified and scored
    as in :func:`identify_eval`. The table is written atomically to ``DIR/identify.parquet``
    (one row per manifest frame, keyed by ``frame``).

    Parameters
    ----------
    path : str or os.PathLike
        The dataset folder (its ``manifest.parquet`` and frames).
    method : str, optional
        Processing method for every frame (processing's ``PROCESS_METHODS``); None chooses
        per frame from its scene.
    catalog : str or os.PathLike, optional
        Catalogue file or folder for the pattern database (None: the default catalogue).
    progress : bool
        Show a progress bar on stderr.

    Returns
    -------
    summary : dict
        The ``eval identify`` summary (correct / wrong / none rates, attitude errors and
        their ratio to the Cramér-Rao bound ...), plus ``frames``, ``dataset`` and ``out``
        (the table's path); only the last three for an empty dataset.
    table : pandas.DataFrame
        One row per frame: ``frame``, ``method``, ``omega_deg_s``, ``axis`` and the metrics
        of ``identify_frame``.

    Raises
    ------
    ValueError
        A frame has no ``noisy_dn`` channel.
    """
    from pathlib import Path

    from tqdm.auto import tqdm

    from starbench.eval.sweep._io import atomic_write_parquet
    from starbench.scenes import scene_from_dict

    manifest, frames = load_dataset(path)
    rows = []
    for r, (frame, noisy, _) in tqdm(zip(manifest.itertuples(index=False), frames,
                                         strict=True), total=len(manifest), desc="identify",
                                     unit="frame", disable=not progress, leave=False):
        if noisy is None:
            msg = f"{path}: frame {r.frame} has no noisy_dn channel"
            raise ValueError(msg)
        sc = scene_from_dict(frame.meta["scene"])
        db = db_for_scene(sc, catalog=catalog)
        m = method or default_method(sc)
        row = identify_frame(sc, frame, noisy, db, method=m)
        rows.append({"frame": int(r.frame), "method": m, "omega_deg_s": sc.motion.omega_deg_s,
                     "axis": sc.motion.axis_name, **row})
    table = pd.DataFrame(rows)
    out = Path(path) / "identify.parquet"
    atomic_write_parquet(table, out)
    summary = summarise_identify(table) if len(table) else {}
    summary.update(frames=int(len(table)), dataset=str(path), out=str(out))
    return summary, table
