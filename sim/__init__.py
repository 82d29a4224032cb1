"""starbench.sim: star tracks, PSFs, radiometry, renderers, noise, calibration frames, the gyro,
frame I/O (the camera model is starbench.scenes.Camera)."""

# Names load on first use (SPEC 1, lazy_loader): `import starbench.X` and the CLI's
# --help stay free of numpy, scipy, pandas and numba until a command needs them.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "renderers": [
            "LensAtlas", "atlas_for", "band_weights", "build_atlas", "dithered", "render_lens",
            "spectral_bands", "RENDERERS", "render", "Frame", "SKY_DEPTH_MAG", "camera_for",
            "distortion_margin_deg", "field_stars", "render_analytic", "start_frame_e",
        ],
        "tracks": [
            "star_rotation", "track_px", "GYRO_PARAMS", "gyro_rate", "processing_rate",
            "rotate_about",
        ],
        "noise": [
            "CALIBRATIONS", "calibration_for", "dark_scale", "master_dark", "master_dark_cached",
            "master_flat", "apply_noise", "check_frame", "cosmic_charge", "cosmic_hits",
            "fixed_patterns", "hot_pixel_mask", "sky_map",
        ],
        "io": [
            "camera_wcs", "tan_wcs", "write_fits_frame", "write_fits_image", "write_hdu",
            "AtomicFiles", "TEMPORARY_GLOB", "check_frame_siblings", "check_output_paths",
            "jsonable", "labels_path", "read_frame", "temporary_path", "write_frame",
        ],
        "optics": [
            "AIRY_ENERGY_INSIDE", "DiffractionPSF", "airy_encircled_energy", "airy_intensity",
            "airy_radius_for_energy", "airy_scale_px", "diffraction_psf", "diffraction_psf_for",
            "oversample_for", "FieldTrace", "LensSummary", "Paraxial", "beam_launch",
            "best_focus_mm", "chief_ray_launch", "lens_summary", "paraxial", "spot_on_plane",
            "spot_rays", "trace_rays", "lens_distortion", "lens_psf", "PSF_SAMPLE_PX",
            "reference_offset_px", "PSFTable",
            "gauss_pillbox_table", "pillbox_table", "psf_table_from_array",
        ],
        "radiometry": [
            "dark_clip_fraction", "mag_for_peak_snr", "peak_fraction_centred", "peak_snr_static",
            "radiometry_summary", "saturation_signal_e", "saturation_v_mag", "MASTER_DARK_FRAMES",
            "noise_sigma_e", "peak_snr",
        ],
        "labels": ["LABEL_COLUMNS", "frame_meta"],
    },
)
