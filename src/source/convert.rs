//! Camera buffers to the pipeline's grey images: pixel formats, side-by-side splitting, and the
//! pairing of two cameras' buffers by capture time. Pure functions, so everything a camera source
//! does to its bytes is tested without a camera.

use super::{Encoded, EncodedFrame, Frame, Images};
pub use crate::recording::split_side_by_side;
use crate::recording::GrayImage;
use std::time::Duration;

/// Pixel formats the camera sources read.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    /// 8-bit grey (V4L2 `GREY`).
    Grey,
    /// Packed YUV 4:2:2 (V4L2 `YUYV`): the luma bytes are taken.
    Yuyv,
    /// Motion JPEG (V4L2 `MJPG`), one JPEG per buffer, decoded from its luma plane.
    Mjpeg,
}

impl PixelFormat {
    /// The V4L2 four-character code.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            PixelFormat::Grey => *b"GREY",
            PixelFormat::Yuyv => *b"YUYV",
            PixelFormat::Mjpeg => *b"MJPG",
        }
    }

    pub fn from_fourcc(code: &[u8; 4]) -> Option<Self> {
        match code {
            b"GREY" => Some(PixelFormat::Grey),
            b"YUYV" => Some(PixelFormat::Yuyv),
            b"MJPG" => Some(PixelFormat::Mjpeg),
            _ => None,
        }
    }

    /// Name as in configuration files.
    pub fn name(self) -> &'static str {
        match self {
            PixelFormat::Grey => "grey",
            PixelFormat::Yuyv => "yuyv",
            PixelFormat::Mjpeg => "mjpeg",
        }
    }

    /// From its name in configuration files.
    pub fn from_name(s: &str) -> Option<Self> {
        match s.to_ascii_lowercase().as_str() {
            "grey" | "gray" => Some(PixelFormat::Grey),
            "yuyv" => Some(PixelFormat::Yuyv),
            "mjpeg" | "mjpg" => Some(PixelFormat::Mjpeg),
            _ => None,
        }
    }
}

/// Why a buffer could not be converted.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ConvertError {
    #[error("a {format} buffer of {width}x{height} needs {expected} bytes, got {got}")]
    Size {
        format: &'static str,
        width: u32,
        height: u32,
        expected: usize,
        got: usize,
    },
    #[error("JPEG: {0}")]
    Jpeg(String),
    #[error("decoded JPEG is {got_w}x{got_h}, the stream is {width}x{height}")]
    JpegSize {
        width: u32,
        height: u32,
        got_w: u32,
        got_h: u32,
    },
}

/// Why an image of a frame could not be decoded, naming it.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    /// A recording's PNG file (the error names the frame and the file).
    #[error("{0}")]
    Png(#[source] crate::recording::RecordingError),
    /// A camera's MJPEG buffer.
    #[error("{camera}: {source}")]
    Jpeg {
        camera: String,
        #[source]
        source: ConvertError,
    },
}

fn reshape(img: &mut GrayImage, width: u32, height: u32) {
    if img.width() != width || img.height() != height {
        *img = GrayImage::new(width, height);
    }
}

/// Converts one buffer of `format` to grey into `out` (reshaped if its size differs).
/// `stride` is the bytes per row of GREY and YUYV buffers (0: packed rows); drivers may pad rows.
pub fn to_gray(
    format: PixelFormat,
    bytes: &[u8],
    width: u32,
    height: u32,
    stride: usize,
    out: &mut GrayImage,
) -> Result<(), ConvertError> {
    let (w, h) = (width as usize, height as usize);
    let bpp = match format {
        PixelFormat::Grey => 1,
        PixelFormat::Yuyv => 2,
        PixelFormat::Mjpeg => return gray_from_jpeg(bytes, width, height, out),
    };
    let stride = if stride == 0 { w * bpp } else { stride };
    // The last row needs only its pixels, not its padding.
    let expected = if h == 0 {
        0
    } else {
        stride * (h - 1) + w * bpp
    };
    if stride < w * bpp || bytes.len() < expected || (format == PixelFormat::Yuyv && w % 2 != 0) {
        return Err(ConvertError::Size {
            format: if bpp == 1 { "GREY" } else { "YUYV" },
            width,
            height,
            expected,
            got: bytes.len(),
        });
    }
    reshape(out, width, height);
    for (y, row) in out.chunks_exact_mut(w).enumerate() {
        let src = &bytes[y * stride..y * stride + w * bpp];
        if bpp == 1 {
            row.copy_from_slice(src);
        } else {
            for (g, p) in row.iter_mut().zip(src.chunks_exact(2)) {
                *g = p[0];
            }
        }
    }
    Ok(())
}

/// Decodes a JPEG to grey into `out` (reshaped if its size differs): a colour JPEG by its luma
/// plane alone, so the chroma planes are not transformed, upsampled or converted.
pub fn gray_from_jpeg(
    bytes: &[u8],
    width: u32,
    height: u32,
    out: &mut GrayImage,
) -> Result<(), ConvertError> {
    use zune_core::{bytestream::ZCursor, colorspace::ColorSpace, options::DecoderOptions};
    let jpeg = |e: &dyn std::fmt::Display| ConvertError::Jpeg(e.to_string());
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::Luma);
    let mut d = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    // The headers first: a buffer of another size is refused before anything is decoded.
    d.decode_headers().map_err(|e| jpeg(&e))?;
    let (w, h) = d
        .dimensions()
        .ok_or_else(|| jpeg(&"no image size in the headers"))?;
    if (w, h) != (width as usize, height as usize) {
        return Err(ConvertError::JpegSize {
            width,
            height,
            got_w: w as u32,
            got_h: h as u32,
        });
    }
    if d.output_colorspace() != Some(ColorSpace::Luma) {
        return Err(jpeg(&format_args!(
            "decodes to {:?}, not grey",
            d.output_colorspace()
        )));
    }
    reshape(out, width, height);
    d.decode_into(out).map_err(|e| jpeg(&e))
}

impl Encoded {
    /// The image as grey of `width` x `height`: decoded (a PNG straight into the image, a JPEG
    /// from its luma plane) or, already grey, as it is (the detector checks its size). The error
    /// names the frame's file or camera.
    pub fn decode(self, width: u32, height: u32) -> Result<GrayImage, DecodeError> {
        match self {
            Encoded::Gray(g) => Ok(g),
            Encoded::Png(file) => file.decode(width, height).map_err(DecodeError::Png),
            Encoded::Jpeg { bytes, camera } => {
                let mut g = GrayImage::new(0, 0);
                gray_from_jpeg(&bytes, width, height, &mut g)
                    .map_err(|source| DecodeError::Jpeg { camera, source })?;
                Ok(g)
            }
        }
    }
}

impl EncodedFrame {
    /// The frame with its images as grey, each `width` x `height`: a pair's two images by
    /// `pair`, given each image and how one is decoded ([`Encoded::decode`]; the pipeline
    /// decodes the right one on a thread of its own meanwhile), and not at all when both are
    /// grey already; a side-by-side image decoded, then split. The error names the image.
    pub fn decode(
        self,
        (width, height): (u32, u32),
        pair: impl FnOnce(
            Encoded,
            Encoded,
        ) -> (
            Result<GrayImage, DecodeError>,
            Result<GrayImage, DecodeError>,
        ),
    ) -> Result<Frame, DecodeError> {
        let (left, right) = match self.images {
            Images::Pair(Encoded::Gray(l), Encoded::Gray(r)) => (l, r),
            Images::Pair(l, r) => {
                let (l, r) = pair(l, r);
                (l?, r?)
            }
            Images::SideBySide(both) => {
                let both = both.decode(2 * width, height)?;
                let (mut l, mut r) = (GrayImage::new(0, 0), GrayImage::new(0, 0));
                split_side_by_side(&both, &mut l, &mut r);
                (l, r)
            }
        };
        Ok(Frame {
            seq: self.seq,
            capture: self.capture,
            stamp: self.stamp,
            left,
            right,
        })
    }
}

/// A buffer waiting for its partner from the other camera.
#[derive(Debug)]
pub struct Stamped<T> {
    /// The driver's capture time (monotonic clock).
    pub time: Duration,
    pub item: T,
}

/// Pairs two cameras' buffers whose capture times are within `tolerance`: each side keeps its
/// newest unpaired buffer; when both sides have one and they are too far apart the older is
/// dropped (its partner was lost), so a stalled camera never pairs stale frames.
#[derive(Debug)]
pub struct Pairer<T> {
    pub tolerance: Duration,
    pending: [Option<Stamped<T>>; 2],
    /// Buffers dropped without a partner.
    pub unpaired: u64,
}

impl<T> Pairer<T> {
    pub fn new(tolerance: Duration) -> Self {
        Self {
            tolerance,
            pending: [None, None],
            unpaired: 0,
        }
    }

    /// Adds a buffer of side `k` (0 left, 1 right); returns a pair `(left, right)` when one
    /// forms.
    pub fn push(&mut self, k: usize, b: Stamped<T>) -> Option<(Stamped<T>, Stamped<T>)> {
        if self.pending[k].replace(b).is_some() {
            // A newer buffer from the same side replaces one that never found a partner.
            self.unpaired += 1;
        }
        let (l, r) = match (&self.pending[0], &self.pending[1]) {
            (Some(l), Some(r)) => (l.time, r.time),
            _ => return None,
        };
        let gap = l.abs_diff(r);
        if gap <= self.tolerance {
            let left = self.pending[0].take()?;
            let right = self.pending[1].take()?;
            return Some((left, right));
        }
        // Too far apart: the older one's partner is gone.
        self.pending[if l < r { 0 } else { 1 }] = None;
        self.unpaired += 1;
        None
    }

    /// Forgets pending buffers (after a reopen).
    pub fn clear(&mut self) {
        self.pending = [None, None];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grey_and_yuyv_respect_stride_and_size() {
        let mut g = GrayImage::new(1, 1);
        // 2x2 GREY with one byte of padding per row.
        to_gray(PixelFormat::Grey, &[1, 2, 0, 3, 4], 2, 2, 3, &mut g).unwrap();
        assert_eq!(g.as_raw(), &vec![1, 2, 3, 4]);
        // 2x1 YUYV: luma bytes.
        to_gray(PixelFormat::Yuyv, &[10, 128, 20, 129], 2, 1, 0, &mut g).unwrap();
        assert_eq!(g.as_raw(), &vec![10, 20]);
        let e = to_gray(PixelFormat::Yuyv, &[0; 3], 2, 1, 0, &mut g).unwrap_err();
        assert!(e.to_string().contains("needs 4 bytes, got 3"), "{e}");
        assert!(to_gray(PixelFormat::Yuyv, &[0; 6], 3, 1, 0, &mut g).is_err());
        assert_eq!(PixelFormat::from_fourcc(b"MJPG"), Some(PixelFormat::Mjpeg));
        assert_eq!(PixelFormat::from_name("yuyv").unwrap().fourcc(), *b"YUYV");
    }

    #[test]
    fn side_by_side_splits_halves() {
        let both = GrayImage::from_raw(4, 2, vec![1, 2, 3, 4, 5, 6, 7, 8]).unwrap();
        let (mut l, mut r) = (GrayImage::new(1, 1), GrayImage::new(1, 1));
        split_side_by_side(&both, &mut l, &mut r);
        assert_eq!(l.as_raw(), &vec![1, 2, 5, 6]);
        assert_eq!(r.as_raw(), &vec![3, 4, 7, 8]);
    }

    #[test]
    fn pairer_pairs_within_tolerance_and_drops_orphans() {
        let ms = Duration::from_millis;
        let s = |t, i| Stamped {
            time: ms(t),
            item: i,
        };
        let mut p = Pairer::new(ms(5));
        assert!(p.push(0, s(100, 'a')).is_none());
        let (l, r) = p.push(1, s(103, 'b')).unwrap();
        assert_eq!((l.item, r.item), ('a', 'b'));
        // The right camera lost a frame: left 133 has no partner; right 166 arrives.
        assert!(p.push(0, s(133, 'c')).is_none());
        assert!(p.push(0, s(166, 'd')).is_none()); // 'c' replaced, unpaired
        assert_eq!(p.unpaired, 1);
        let (l, r) = p.push(1, s(168, 'e')).unwrap();
        assert_eq!((l.item, r.item), ('d', 'e'));
        // Far apart: the older is dropped, the newer waits.
        assert!(p.push(1, s(200, 'f')).is_none());
        assert!(p.push(0, s(230, 'g')).is_none());
        assert_eq!(p.unpaired, 2);
        let (l, r) = p.push(1, s(232, 'h')).unwrap();
        assert_eq!((l.item, r.item), ('g', 'h'));
    }

    #[test]
    fn mjpeg_decodes_to_grey_of_the_stream_size() {
        let img = GrayImage::from_fn(32, 16, |x, y| image::Luma([(x * 8 + y) as u8]));
        let mut jpg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 95)
            .encode_image(&img)
            .unwrap();
        let mut g = GrayImage::new(1, 1);
        to_gray(PixelFormat::Mjpeg, &jpg, 32, 16, 0, &mut g).unwrap();
        let err = g
            .as_raw()
            .iter()
            .zip(img.as_raw())
            .map(|(a, b)| (*a as i32 - *b as i32).abs())
            .max()
            .unwrap();
        assert!(err <= 4, "JPEG round trip off by {err}");
        assert!(matches!(
            to_gray(PixelFormat::Mjpeg, &jpg, 16, 16, 0, &mut g),
            Err(ConvertError::JpegSize { .. })
        ));
        assert!(to_gray(PixelFormat::Mjpeg, &jpg[..20], 32, 16, 0, &mut g).is_err());
    }
}
