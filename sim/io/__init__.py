"""Frame I/O: frames and their label tables on disk (atomic writes, sibling checks) and FITS frames
with their WCS."""

# Names load on first use (SPEC 1, lazy_loader), as in the stage's __init__.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_fits": ["camera_wcs", "tan_wcs", "write_fits_frame", "write_fits_image", "write_hdu"],
        "_frame_files": [
            "AtomicFiles", "TEMPORARY_GLOB", "check_frame_siblings", "check_output_paths",
            "jsonable", "labels_path", "read_frame", "temporary_path", "write_frame",
        ],
    },
)
