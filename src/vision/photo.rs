//! Photos on disk: the folder's image files, and each file read once, checked from its header before anything is
//! decoded (a photo too large to be a camera's is refused, a JPEG cut short is named as such instead of being used
//! half grey), then decoded (PNG by the `png` crate, much faster than OpenCV's decoder here; the rest by OpenCV).
//! A photo for colour detection must have colour.

use crate::files::{self, FileError};
use opencv::core::{Mat, Vector};
use opencv::imgcodecs;
use opencv::prelude::*;
use std::fmt;
use std::path::{Path, PathBuf};

/// The widest and tallest photo read (px): the largest camera resolution the config accepts.
pub const MAX_SIDE_PX: u32 = crate::config::MAX_CAMERA_SIDE_PX;

/// The largest photo file read (256 MiB: an uncompressed 8192 x 8192 BMP is 201 MB).
pub const MAX_FILE_BYTES: u64 = 256 << 20;

/// The extensions of the files a folder of photos is made of.
pub const EXTENSIONS: [&str; 6] = ["png", "jpg", "jpeg", "bmp", "tif", "tiff"];

/// A photo, or a folder of them, that cannot be used: the file and the reason.
#[derive(Debug)]
pub enum PhotoError {
    /// Missing, not a file, too large a file, or unreadable.
    File(FileError),
    /// Its header says it is larger than any camera's photo.
    TooLarge { path: PathBuf, width: u32, height: u32 },
    /// The file ends before the image does.
    Truncated { path: PathBuf, format: &'static str },
    /// The decoder cannot make an image of it.
    Undecodable { path: PathBuf, reason: String },
    /// Every pixel is grey: there are no colours to tell objects apart by.
    NoColour { path: PathBuf },
    /// A folder that cannot be listed.
    CannotList { dir: PathBuf, source: std::io::Error },
    /// A folder without image files.
    NoImages { dir: PathBuf },
}

impl fmt::Display for PhotoError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PhotoError::File(e) => write!(f, "{e}"),
            PhotoError::TooLarge { path, width, height } => write!(
                f,
                "{}: is {width}x{height} px, larger than the {MAX_SIDE_PX} px each way a photo may be",
                path.display()
            ),
            PhotoError::Truncated { path, format } => {
                write!(f, "{}: the {format} file is cut short (copied or written only in part?)", path.display())
            }
            PhotoError::Undecodable { path, reason } => write!(f, "{}: cannot read it as an image: {reason}", path.display()),
            PhotoError::NoColour { path } => write!(
                f,
                "{}: has no colour (every pixel is grey), so objects cannot be told apart by colour: use a colour photo",
                path.display()
            ),
            PhotoError::CannotList { dir, source } => write!(f, "{}: cannot list the folder: {source}", dir.display()),
            PhotoError::NoImages { dir } => {
                write!(f, "{}: no images (.png, .jpg, .bmp, .tif) in the folder", dir.display())
            }
        }
    }
}

impl std::error::Error for PhotoError {}

impl From<FileError> for PhotoError {
    fn from(e: FileError) -> Self {
        PhotoError::File(e)
    }
}

/// A Mat's pixel bytes, row after row: borrowed when the Mat is one continuous block, else from a continuous copy
/// (a region of interest, for instance).
pub fn pixel_bytes(mat: &Mat) -> opencv::Result<std::borrow::Cow<'_, [u8]>> {
    if mat.is_continuous() {
        Ok(std::borrow::Cow::Borrowed(mat.data_bytes()?))
    } else {
        Ok(std::borrow::Cow::Owned(mat.try_clone()?.data_bytes()?.to_vec()))
    }
}

/// Reads a photo as 8-bit grayscale.
pub fn load_gray(path: &Path) -> Result<Mat, PhotoError> {
    let bytes = read_checked(path)?;
    decode_opencv(path, &bytes, imgcodecs::IMREAD_GRAYSCALE)
}

/// Reads a photo as 8-bit BGR; one without colour is refused.
pub fn load_color(path: &Path) -> Result<Mat, PhotoError> {
    let bytes = read_checked(path)?;
    let bgr = if bytes.starts_with(PNG_SIGNATURE) {
        decode_png(&bytes).map_err(|e| PhotoError::Undecodable { path: path.to_owned(), reason: e.to_string() })?
    } else {
        decode_opencv(path, &bytes, imgcodecs::IMREAD_COLOR)?
    };
    let pixels = bgr.data_bytes().map_err(|e| undecodable(path, &e))?;
    if pixels.chunks_exact(3).all(|p| p[0] == p[1] && p[1] == p[2]) {
        return Err(PhotoError::NoColour { path: path.to_owned() });
    }
    Ok(bgr)
}

/// The image files in a folder (by extension), sorted by name; a folder without any is an error.
pub fn image_files(dir: &Path) -> Result<Vec<PathBuf>, PhotoError> {
    let entries = std::fs::read_dir(dir).map_err(|e| PhotoError::CannotList { dir: dir.to_owned(), source: e })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(PhotoError::NoImages { dir: dir.to_owned() });
    }
    Ok(files)
}

const PNG_SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";

/// The file's bytes, after its header has passed: not larger than [`MAX_SIDE_PX`] each way, and for a JPEG or BMP,
/// the whole image present.
fn read_checked(path: &Path) -> Result<Vec<u8>, PhotoError> {
    let bytes = files::read_bytes(path, MAX_FILE_BYTES)?;
    let Header { size, truncated } = header(&bytes);
    if let Some((width, height)) = size.filter(|&(w, h)| w > MAX_SIDE_PX || h > MAX_SIDE_PX) {
        return Err(PhotoError::TooLarge { path: path.to_owned(), width, height });
    }
    if let Some(format) = truncated {
        return Err(PhotoError::Truncated { path: path.to_owned(), format });
    }
    Ok(bytes)
}

/// What a photo's header says (nothing, for a format not read here: OpenCV decides).
#[derive(Debug, Default, PartialEq, Eq)]
struct Header {
    /// Width and height (px).
    size: Option<(u32, u32)>,
    /// The format, if the file ends before the image does.
    truncated: Option<&'static str>,
}

impl Header {
    fn size(w: u32, h: u32) -> Header {
        Header { size: Some((w, h)), truncated: None }
    }

    fn cut(format: &'static str, size: Option<(u32, u32)>) -> Header {
        Header { size, truncated: Some(format) }
    }
}

fn be16(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from(u16::from_be_bytes([*b.get(at)?, *b.get(at + 1)?])))
}

fn le16(b: &[u8], at: usize, big: bool) -> Option<u32> {
    let v = [*b.get(at)?, *b.get(at + 1)?];
    Some(u32::from(if big { u16::from_be_bytes(v) } else { u16::from_le_bytes(v) }))
}

fn le32(b: &[u8], at: usize, big: bool) -> Option<u32> {
    let v = [*b.get(at)?, *b.get(at + 1)?, *b.get(at + 2)?, *b.get(at + 3)?];
    Some(if big { u32::from_be_bytes(v) } else { u32::from_le_bytes(v) })
}

/// The size (and for JPEG and BMP, whether the file is whole) from the bytes of a PNG, JPEG, BMP or TIFF file.
fn header(b: &[u8]) -> Header {
    if b.starts_with(PNG_SIGNATURE) {
        // The first chunk is IHDR: width and height, big-endian. (A PNG cut short fails in its decoder.)
        return match (be32(b, 16), be32(b, 20)) {
            (Some(w), Some(h)) => Header::size(w, h),
            _ => Header::cut("PNG", None),
        };
    }
    if b.starts_with(&[0xFF, 0xD8]) {
        return jpeg(b);
    }
    if b.starts_with(b"BM") {
        return bmp(b);
    }
    let big = b.starts_with(b"MM\0*");
    if big || b.starts_with(b"II*\0") {
        return tiff(b, big);
    }
    Header::default()
}

fn be32(b: &[u8], at: usize) -> Option<u32> {
    le32(b, at, true)
}

/// A JPEG's size from its frame header, walking its segments to the end-of-image marker (entropy-coded data
/// cannot hold a marker, so a file without one after its last scan was cut short).
fn jpeg(b: &[u8]) -> Header {
    let mut size = None;
    let cut = |size| Header::cut("JPEG", size);
    let mut i = 2;
    loop {
        // A marker: 0xFF (any number of fill bytes), then its code.
        if b.get(i) != Some(&0xFF) {
            return cut(size);
        }
        while b.get(i) == Some(&0xFF) {
            i += 1;
        }
        let Some(&code) = b.get(i) else { return cut(size) };
        i += 1;
        match code {
            // End of image.
            0xD9 => return Header { size, truncated: None },
            // Markers without a segment.
            0x01 | 0xD0..=0xD7 => continue,
            _ => {}
        }
        let Some(len) = be16(b, i).map(|l| l as usize) else { return cut(size) };
        if len < 2 || i + len > b.len() {
            // A frame header that is there in part still says the size.
            if (0xC0..=0xCF).contains(&code) && ![0xC4, 0xC8, 0xCC].contains(&code) {
                if let (Some(h), Some(w)) = (be16(b, i + 3), be16(b, i + 5)) {
                    return cut(Some((w, h)));
                }
            }
            return cut(size);
        }
        // Start of frame (any but DHT, JPG and DAC): precision, height, width.
        if (0xC0..=0xCF).contains(&code) && ![0xC4, 0xC8, 0xCC].contains(&code) {
            if let (Some(h), Some(w)) = (be16(b, i + 3), be16(b, i + 5)) {
                size = Some((w, h));
            }
        }
        i += len;
        if code == 0xDA {
            // Entropy-coded data, up to the next marker (0xFF 0x00 is a stuffed byte, 0xFF 0xD0..D7 a restart).
            loop {
                match (b.get(i), b.get(i + 1)) {
                    (Some(0xFF), Some(0x00 | 0xD0..=0xD7)) => i += 2,
                    (Some(0xFF), Some(_)) => break,
                    (Some(_), _) => i += 1,
                    (None, _) => return cut(size),
                }
            }
        }
    }
}

/// A BMP's size, and for an uncompressed one, whether its pixels are all there.
fn bmp(b: &[u8]) -> Header {
    let (Some(offset), Some(w), Some(h), Some(bits), Some(compression)) =
        (le32(b, 10, false), le32(b, 18, false), le32(b, 22, false), le16(b, 28, false), le32(b, 30, false))
    else {
        return Header::cut("BMP", None);
    };
    // Sizes are signed (a negative height is a top-down image).
    let (w, h) = ((w as i32).unsigned_abs(), (h as i32).unsigned_abs());
    // BI_RGB and BI_BITFIELDS store rows of whole 32-bit words.
    if matches!(compression, 0 | 3) {
        let row = (u64::from(bits) * u64::from(w)).div_ceil(32) * 4;
        if (b.len() as u64) < u64::from(offset) + row * u64::from(h) {
            return Header::cut("BMP", Some((w, h)));
        }
    }
    Header::size(w, h)
}

/// A TIFF's size from its first image's ImageWidth and ImageLength tags.
fn tiff(b: &[u8], big: bool) -> Header {
    let read = || -> Option<(u32, u32)> {
        let ifd = le32(b, 4, big)? as usize;
        let n = le16(b, ifd, big)? as usize;
        let (mut w, mut h) = (None, None);
        for k in 0..n {
            let e = ifd + 2 + 12 * k;
            // SHORT (3) or LONG (4), one value, in the entry itself.
            let value = match le16(b, e + 2, big)? {
                3 => le16(b, e + 8, big)?,
                _ => le32(b, e + 8, big)?,
            };
            match le16(b, e, big)? {
                256 => w = Some(value),
                257 => h = Some(value),
                _ => {}
            }
        }
        Some((w?, h?))
    };
    read().map_or(Header::cut("TIFF", None), |(w, h)| Header::size(w, h))
}

fn undecodable(path: &Path, e: &opencv::Error) -> PhotoError {
    PhotoError::Undecodable { path: path.to_owned(), reason: e.message.clone() }
}

/// OpenCV's decoding of the bytes; an empty result (what OpenCV gives for data it cannot read) is an error.
fn decode_opencv(path: &Path, bytes: &[u8], flags: i32) -> Result<Mat, PhotoError> {
    let img = imgcodecs::imdecode(&Vector::<u8>::from_slice(bytes), flags).map_err(|e| undecodable(path, &e))?;
    if img.empty() {
        return Err(PhotoError::Undecodable {
            path: path.to_owned(),
            reason: "not an image format OpenCV reads".into(),
        });
    }
    Ok(img)
}

/// A PNG file's bytes as an 8-bit BGR Mat (palette, grey, alpha and 16-bit images converted).
fn decode_png(bytes: &[u8]) -> Result<Mat, Box<dyn std::error::Error>> {
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = decoder.read_info()?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf)?;
    let channels = info.color_type.samples();
    let (w, h) = (info.width as i32, info.height as i32);
    let mut mat = Mat::new_rows_cols_with_default(h, w, opencv::core::CV_8UC3, opencv::core::Scalar::all(0.0))?;
    let out = mat.data_bytes_mut()?;
    for (dst, src) in out.chunks_exact_mut(3).zip(buf[..info.buffer_size()].chunks_exact(channels)) {
        let [r, g, b] = if channels >= 3 { [src[0], src[1], src[2]] } else { [src[0]; 3] };
        dst.copy_from_slice(&[b, g, r]);
    }
    Ok(mat)
}

#[cfg(test)]
mod tests {
    use super::{header, Header};

    /// A minimal baseline JPEG's segments: SOI, SOF0 of 640x480, SOS, two bytes of scan data (one stuffed), EOI.
    fn jpeg() -> Vec<u8> {
        let mut b = vec![0xFF, 0xD8];
        b.extend([0xFF, 0xC0, 0x00, 0x0B, 0x08, 0x01, 0xE0, 0x02, 0x80, 0x01, 0x01, 0x11, 0x00]);
        b.extend([0xFF, 0xDA, 0x00, 0x08, 0x01, 0x01, 0x00, 0x00, 0x3F, 0x00]);
        b.extend([0x12, 0xFF, 0x00, 0x34, 0xFF, 0xD9]);
        b
    }

    #[test]
    fn a_jpeg_is_whole_only_up_to_its_end_marker() {
        let whole = jpeg();
        assert_eq!(header(&whole), Header::size(640, 480));
        for cut in [whole.len() - 1, whole.len() - 2, whole.len() - 4, 12] {
            assert_eq!(header(&whole[..cut]), Header::cut("JPEG", Some((640, 480))), "cut at {cut}");
        }
        assert_eq!(header(&whole[..3]), Header::cut("JPEG", None));
    }

    #[test]
    fn a_bmp_is_whole_only_with_all_its_rows() {
        // 2x2, 24 bits: rows of 8 bytes (6 padded to a word) after a 54-byte header.
        let mut b = vec![0u8; 54 + 16];
        b[..2].copy_from_slice(b"BM");
        b[10..14].copy_from_slice(&54u32.to_le_bytes());
        b[18..22].copy_from_slice(&2i32.to_le_bytes());
        b[22..26].copy_from_slice(&(-2i32).to_le_bytes());
        b[28..30].copy_from_slice(&24u16.to_le_bytes());
        assert_eq!(header(&b), Header::size(2, 2));
        assert_eq!(header(&b[..b.len() - 1]), Header::cut("BMP", Some((2, 2))));
    }
}
