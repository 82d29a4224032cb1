"""``starbench catalog ...``: the Tycho-2 table (info, query, fetch, build-subset) and, from
cli/_identify.py, the pattern database (build-db)."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from starbench.eval._errors import UsageError
from starbench.eval.cli._argtypes import finite
from starbench.eval.cli._json import emit_json

log = logging.getLogger("starbench")

__all__ = ["register"]


def _cmd_catalog_info(args) -> int:
    from starbench.catalog import load_tycho2, resolve_source

    src = resolve_source(args.catalog)
    timing: dict = {}
    table = load_tycho2(args.catalog, timing=timing)
    out = {
        "source": src.kind,
        "path": str(src.path),
        "files": [p.name for p in src.files],
        "records": int(len(table)),
        "main_records": int((table["source"] == "main").sum()),
        "suppl_1_records": int((table["source"] == "suppl_1").sum()),
        "mag_limit": args.mag_limit,
        "stars": int((table["v_mag"] < args.mag_limit).sum())
        if args.mag_limit is not None
        else int(table["v_mag"].notna().sum()),
    }
    if args.timing:
        from starbench.catalog import cache_dir

        # Cold: parse with the cache bypassed; warm: the Parquet cache (written if absent).
        cold: dict = {}
        load_tycho2(args.catalog, use_cache=False, timing=cold)
        load_tycho2(args.catalog)  # make sure the cache exists
        warm: dict = {}
        load_tycho2(args.catalog, timing=warm)
        out["cold_parse_s"] = round(cold["seconds"], 4)
        out["warm_load_s"] = round(warm["seconds"], 4)
        out["speedup"] = round(cold["seconds"] / warm["seconds"], 1)
        out["cache_dir"] = str(cache_dir())
        # Field query after load: the paper's 16 deg field (RA 150, Dec 15), V < 6.95.
        from starbench.catalog import StarIndex

        index = StarIndex(table)
        times = []
        for _ in range(21):
            t0 = time.perf_counter()
            index.query(150.0, 15.0, fov_deg=16.0, mag_limit=6.95)
            times.append(time.perf_counter() - t0)
        out["query_ms"] = round(1e3 * sorted(times)[len(times) // 2], 3)
    if args.json:
        emit_json(out)
    else:
        for k, v in out.items():
            print(f"{k:>16}: {v}")
    return 0


def _cmd_catalog_query(args) -> int:
    from starbench.catalog import StarIndex, load_tycho2

    if (args.fov_deg is None) == (args.radius_deg is None):
        raise UsageError("give exactly one of --fov-deg or --radius-deg")
    if args.out:  # before the query: a folder or an unwritable place is refused at once
        from starbench.sim import check_output_paths

        check_output_paths(args.out, option="--out")
    table = load_tycho2(args.catalog)
    index = StarIndex(table)
    t0 = time.perf_counter()
    stars = index.query(args.ra, args.dec, radius_deg=args.radius_deg, fov_deg=args.fov_deg,
                        roll_deg=args.roll_deg, mag_limit=args.mag_limit,
                        margin_deg=args.margin_deg, epoch=args.epoch)
    log.info("query: %d stars in %.2f ms", len(stars), 1e3 * (time.perf_counter() - t0))
    cols = ["tyc_id", "ra_deg", "dec_deg", "v_mag", "vt_mag", "bt_mag", "bv_mag", "hip",
            "pmra_mas_yr", "pmdec_mas_yr", "source", "pos_flag", "pos_epoch_yr", "mag_flag"]
    stars = stars[cols]
    fmt = args.format
    if fmt == "parquet" and args.out is None:
        raise UsageError("--format parquet needs --out FILE")
    if fmt == "parquet":
        from starbench.sim import AtomicFiles

        with AtomicFiles() as files:
            stars.to_parquet(files.add(args.out), index=False)
    elif fmt == "csv":
        text = stars.to_csv(index=False, float_format="%.8f")
        if args.out:
            _write_text(args.out, text)
        else:
            sys.stdout.write(text)
    else:
        import pandas as pd

        with pd.option_context("display.max_rows", None, "display.width", 160):
            text = stars[["tyc_id", "hip", "ra_deg", "dec_deg", "v_mag", "bv_mag", "source"]
                         ].to_string(index=False)
        header = (f"{len(stars)} stars, V < {args.mag_limit}, around RA {args.ra} deg, "
                  f"Dec {args.dec} deg ({table.attrs['source']} catalogue)\n")
        if args.out:
            _write_text(args.out, header + text + "\n")
        else:
            print(header + text)
    return 0


def _write_text(path, text: str) -> None:
    """Write ``text`` under a temporary name and rename it into place."""
    from starbench.sim import AtomicFiles

    with AtomicFiles() as files:
        files.add(path).write_text(text, encoding="utf-8")


def _cmd_catalog_fetch(args) -> int:
    from starbench.catalog import CDS_BASE_URL, fetch, user_catalog_dir

    dest = Path(args.dest) if args.dest else user_catalog_dir()
    files = fetch(dest, base_url=args.base_url or CDS_BASE_URL, progress=not args.json)
    if args.json:
        emit_json({"dest": str(dest), "files": [p.name for p in files]})
    else:
        print(f"fetched {len(files)} files into {dest} (checksums ok)")
    return 0


def _cmd_catalog_build_subset(args) -> int:
    from starbench.catalog import build_subset

    res = build_subset(args.from_dir, args.out, vt_max=args.vt_max)
    if args.json:
        emit_json(res)
    else:
        print(f"wrote {res['records']} records to {res['out']} "
              f"(sha256 of uncompressed: {res['sha256_uncompressed']})")
    return 0


# --------------------------------------------------------------------------- parser
def register(sub) -> None:
    """Add ``starbench catalog info|query|fetch|build-subset|build-db`` and their options.

    Parameters
    ----------
    sub : argparse._SubParsersAction
        The ``starbench`` parser's sub-commands.
    """
    p = sub.add_parser("catalog", help="Tycho-2 catalogue: info, query, fetch, build-subset")
    csub = p.add_subparsers(dest="catalog_cmd", required=True)

    info = csub.add_parser("info", help="which catalogue is used and how many stars it holds")
    info.add_argument("--catalog", help="catalogue file or folder (default: see docs/catalogue.md)")
    info.add_argument("--mag-limit", type=finite("--mag-limit"), default=None,
                      help="count stars with V < M")
    info.add_argument("--timing", action="store_true", help="time a cold parse and a warm load")
    info.add_argument("--json", action="store_true")
    info.set_defaults(func=_cmd_catalog_info)

    q = csub.add_parser("query", help="stars in a field")
    q.add_argument("--catalog")
    q.add_argument("--ra", type=finite("--ra"), required=True, help="boresight RA, deg")
    q.add_argument("--dec", type=finite("--dec"), required=True, help="boresight Dec, deg")
    q.add_argument("--fov-deg", type=finite("--fov-deg"), help="square field side length, deg")
    q.add_argument("--radius-deg", type=finite("--radius-deg"), help="cone radius, deg")
    q.add_argument("--roll-deg", type=finite("--roll-deg"), default=0.0)
    q.add_argument("--margin-deg", type=finite("--margin-deg"), default=0.0,
                   help="extra margin (for trails)")
    q.add_argument("--mag-limit", type=finite("--mag-limit"), default=None, help="keep V < M")
    q.add_argument("--epoch", default=None, help="observation epoch, Julian year (2000.0)")
    q.add_argument("--format", choices=["table", "csv", "parquet"], default="table")
    q.add_argument("--out", help="write to FILE instead of stdout")
    q.set_defaults(func=_cmd_catalog_query)

    f = csub.add_parser("fetch", help="download the full Tycho-2 from CDS (resumable)")
    f.add_argument("--dest", help="folder (default: the user cache dir)")
    f.add_argument("--base-url", default=None, help=argparse.SUPPRESS)
    f.add_argument("--json", action="store_true")
    f.set_defaults(func=_cmd_catalog_fetch)

    b = csub.add_parser("build-subset", help="rebuild the embedded VT-limited subset")
    b.add_argument("--from", dest="from_dir", required=True, help="folder of the full files")
    b.add_argument("--vt-max", type=finite("--vt-max"), default=9.0)
    b.add_argument("--out", required=True)
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=_cmd_catalog_build_subset)

    from starbench.eval.cli._identify import add_build_db

    add_build_db(csub)
