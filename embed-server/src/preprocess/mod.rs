//! Image preprocessing, matching the HF image processors.
