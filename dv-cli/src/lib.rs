//! The parsers of the `dv` binary (`dv-cli`) for the files a user hands it — images (PNG,
//! JPEG, PPM, PGM, 16-bit PNG), disparities (PFM, KITTI 16-bit PNG) and rig calibrations
//! (stereodemo JSON, OpenCV FileStorage YAML / XML) — and its staged, atomic file writes.
//! A library so that the fuzz targets (`tests/fuzz`) and tests call exactly what `dv` runs.
//!
//! ```
//! let pfm = b"Pf\n2 1\n-1.0\n\x00\x00\x80\x3f\x00\x00\x00\x40";
//! let map = dv_cli::io::parse_pfm(pfm).unwrap();
//! assert_eq!((map.width, map.height, map.data.clone()), (2, 1, vec![1.0, 2.0]));
//! ```

pub mod io;
pub mod metric;
