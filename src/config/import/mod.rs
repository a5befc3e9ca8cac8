//! Importers for in-air stereo calibrations that people already have, and writers for the same
//! formats.
//!
//! | Loader            | Format                                   | Extrinsics convention in the file      | Units |
//! |-------------------|------------------------------------------|----------------------------------------|-------|
//! | [`load_opencv`]   | `cv::FileStorage` YAML or JSON, or plain YAML lists (`stereoCalibrate`'s K1 D1 K2 D2 R T) | `X2 = R X1 + T` (left to right) | mm unless told (`unit_scale`) |
//! | [`load_kalibr`]   | Kalibr camchain YAML (`cam0`, `cam1`)     | `T_cn_cnm1`: cam0 to cam1 coordinates   | m     |
//! | [`load_ros_pair`] | two ROS `camera_info` YAML files          | from the rectification, or an extrinsics file | m (P's Tx) |
//!
//! Everything is converted to the crate's convention
//! ([`StereoRig`](crate::geometry::camera::StereoRig)): the rotation and translation take
//! right-camera coordinates to left-camera coordinates, `X_left = R X_right + T`, with `T` the
//! right camera centre in the left frame in millimetres.
//!
//! Every error names the file, and the key where there is one
//! (`left.yaml: key camera_matrix.data: expected 9 numbers, got 8`). Nothing here panics on a
//! user's file.
//!
//! Format notes worth knowing:
//! - `cv::FileStorage` YAML starts with `%YAML:1.0`, which YAML 1.2 parsers reject; the line is
//!   blanked (not removed, so error line numbers stay right). Matrices are tagged
//!   `!!opencv-matrix`; tags are ignored. Integral doubles are written `452.` (valid YAML 1.2).
//!   OpenCV XML storage is not supported.
//! - OpenCV's JSON writer uses `452.0` and `%.16e`; YAML vs JSON is chosen by content (a first
//!   non-blank `{` means JSON), not by the file extension.
//! - ROS's `camera_calibration` writes every number with `%8f` (six decimals), so its rectification
//!   matrices are orthonormal only to a few 1e-6. They are accepted to 1e-5 and projected onto the
//!   nearest rotation. It also writes `cols: 5` for eight rational-model coefficients, so the
//!   declared shape of `distortion_coefficients` is not checked against its data.
//!
//! One idea a module: `document` (the YAML/JSON tree and the loaded file), `values` (numbers,
//! matrices, sizes and cameras read from it), one reader per format (`opencv`, `kalibr`, `ros`)
//! and `write` (the writers). The error type is here, since every module returns it.

mod document;
mod kalibr;
mod opencv;
mod ros;
mod values;
mod write;

pub use kalibr::load_kalibr;
pub use opencv::load_opencv;
pub use ros::load_ros_pair;
pub use write::{opencv_stereo_yaml, ros_camera_info_yaml};

use super::error::InvalidValue;
use std::fmt;
use std::path::{Path, PathBuf};

/// An import failure. The message always names the file, and the key where there is one.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// The file could not be read.
    #[error("{}: cannot read: {source}", file.display())]
    Read {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file is not valid YAML / JSON (or is truncated); `key` is the top-level key the error
    /// is in, when it can be told.
    #[error("{}: {}{message}", file.display(), KeyPrefix(key.as_deref()))]
    Syntax {
        file: PathBuf,
        key: Option<String>,
        message: String,
    },
    /// One or more bad or missing values, each with its dotted key.
    #[error("{}", ProblemList(file, problems))]
    Invalid {
        file: PathBuf,
        problems: Vec<InvalidValue>,
    },
    /// A problem that belongs to no single key.
    #[error("{}: {reason}", file.display())]
    Bad { file: PathBuf, reason: String },
}

impl ImportError {
    /// The file the error is about.
    pub fn file(&self) -> &Path {
        match self {
            ImportError::Read { file, .. }
            | ImportError::Syntax { file, .. }
            | ImportError::Invalid { file, .. }
            | ImportError::Bad { file, .. } => file,
        }
    }

    /// The (first) key the error is about, if any.
    pub fn key(&self) -> Option<&str> {
        match self {
            ImportError::Syntax { key, .. } => key.as_deref(),
            ImportError::Invalid { problems, .. } => problems.first().map(|p| p.key.as_str()),
            _ => None,
        }
    }

    fn invalid(file: &Path, key: impl Into<String>, reason: impl Into<String>) -> Self {
        ImportError::Invalid {
            file: file.to_path_buf(),
            problems: vec![InvalidValue::new(key, reason)],
        }
    }

    fn bad(file: &Path, reason: impl Into<String>) -> Self {
        ImportError::Bad {
            file: file.to_path_buf(),
            reason: reason.into(),
        }
    }
}

struct KeyPrefix<'a>(Option<&'a str>);

impl fmt::Display for KeyPrefix<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.0 {
            Some(k) => write!(f, "key {k}: "),
            None => Ok(()),
        }
    }
}

struct ProblemList<'a>(&'a PathBuf, &'a [InvalidValue]);

impl fmt::Display for ProblemList<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: ", self.0.display())?;
        for (i, p) in self.1.iter().enumerate() {
            if i > 0 {
                f.write_str("; ")?;
            }
            write!(f, "key {}: {}", p.key, p.reason)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::document::Doc;
    use super::kalibr::kalibr_from_doc;
    use super::opencv::opencv_from_doc;
    use super::ros::ros_from_docs;
    use std::path::Path;

    /// Every prefix of every sample file loads or fails with a message naming the file; none
    /// panics. (In memory: the integration tests cover the file path with a coarser stride.)
    #[test]
    fn every_truncation_of_the_samples_fails_cleanly() {
        let samples: [(&str, &str); 5] = [
            (
                "opencv_stereo.yaml",
                include_str!("../../../tests/data/camera/opencv_stereo.yaml"),
            ),
            (
                "opencv_stereo.json",
                include_str!("../../../tests/data/camera/opencv_stereo.json"),
            ),
            (
                "stereo_plain.yaml",
                include_str!("../../../tests/data/camera/stereo_plain.yaml"),
            ),
            (
                "camchain-gelstereo.yaml",
                include_str!("../../../tests/data/camera/camchain-gelstereo.yaml"),
            ),
            (
                "ros_right.yaml",
                include_str!("../../../tests/data/camera/ros_right.yaml"),
            ),
        ];
        let left = include_str!("../../../tests/data/camera/ros_left.yaml");
        let left = Doc::parse(Path::new("ros_left.yaml"), left).unwrap();
        for (name, text) in samples {
            let path = Path::new(name);
            let mut loaded = 0;
            for cut in (0..=text.len()).filter(|&c| text.is_char_boundary(c)) {
                let result = Doc::parse(path, &text[..cut]).and_then(|doc| match name {
                    "camchain-gelstereo.yaml" => kalibr_from_doc(&doc),
                    "ros_right.yaml" => ros_from_docs(&left, &doc, None),
                    _ => opencv_from_doc(&doc, None, 1.0),
                });
                match result {
                    Ok(_) => loaded += 1,
                    Err(e) => {
                        let msg = e.to_string();
                        assert!(msg.starts_with(name), "{name} cut at {cut}: {msg}");
                    }
                }
            }
            // Only the complete file, cuts in unused trailing keys or the last digits of a number
            // still load.
            assert!(
                loaded < text.len() / 3,
                "{name}: {loaded} truncations loaded"
            );
        }
    }
}
