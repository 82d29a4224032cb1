"""Optics: the point-spread functions the analytic renderer draws with (pixel-integrated Gaussian
and defocus-disk tables, the Airy pattern of a circular aperture) and the sequential ray tracer
of a lens prescription."""

# Names load on first use (SPEC 1, lazy_loader), as in the stage's __init__.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_airy": [
            "AIRY_ENERGY_INSIDE", "DiffractionPSF", "airy_encircled_energy", "airy_intensity",
            "airy_radius_for_energy", "airy_scale_px", "diffraction_psf", "diffraction_psf_for",
            "oversample_for",
        ],
        "_raytrace": [
            "FieldTrace", "LensSummary", "Paraxial", "beam_launch", "best_focus_mm",
            "chief_ray_launch", "lens_summary", "paraxial", "spot_on_plane", "spot_rays",
            "trace_rays",
        ],
        "_psf_tables": ["PSFTable", "gauss_pillbox_table", "pillbox_table", "psf_table_from_array"],
        "_lens_camera": ["PSF_SAMPLE_PX", "lens_distortion", "lens_psf", "reference_offset_px"],
    },
)
