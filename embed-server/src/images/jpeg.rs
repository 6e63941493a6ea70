//! Whether a JPEG file is whole, by walking its structure: the decoder
//! fills a truncated scan with grey instead of failing, so a cut upload
//! would otherwise embed as a half-grey picture.
//!
//! The walk follows the markers as a decoder does (ITU T.81, annex B):
//! length-prefixed segments are skipped whole, so `FF DA … FF D9` inside a
//! comment or an EXIF thumbnail (APP1) is never taken for the image's own
//! scan and end; a scan's entropy-coded data runs to the next marker that
//! is neither a stuffed `FF 00` nor a restart `FF D0`–`FF D7`. The file is
//! whole when the walk reaches the end-of-image marker after at least one
//! scan; bytes after it (camera trailers) are allowed.

/// Why a JPEG is not whole.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Incomplete {
    /// No start-of-image marker (`FF D8`) at the start.
    NoStart,
    /// The file ends inside a segment (its length runs past the end).
    InSegment,
    /// The file ends inside a scan's entropy-coded data.
    InScan,
    /// The file ends between segments, before the end-of-image marker.
    NoEnd,
    /// End-of-image before any scan: no picture at all.
    NoScan,
    /// A length field below 2, which no encoder writes.
    BadLength,
}

impl Incomplete {
    /// A sentence for the client.
    pub fn describe(self) -> &'static str {
        match self {
            Incomplete::NoStart => "the JPEG has no start-of-image marker",
            Incomplete::InSegment => "the JPEG ends inside a segment (truncated upload?)",
            Incomplete::InScan => "the JPEG ends inside its image data (truncated upload?)",
            Incomplete::NoEnd => "the JPEG ends before its end-of-image marker (truncated upload?)",
            Incomplete::NoScan => "the JPEG has no image data before its end-of-image marker",
            Incomplete::BadLength => "the JPEG has a segment with an invalid length",
        }
    }
}

/// `Ok` when `bytes` is a JPEG that reaches its end-of-image marker.
pub fn check_complete(bytes: &[u8]) -> Result<(), Incomplete> {
    if !bytes.starts_with(&[0xFF, 0xD8]) {
        return Err(Incomplete::NoStart);
    }
    let mut at = 2;
    let mut scans = 0usize;
    loop {
        // A marker: FF, any fill FFs, then the code.
        if at >= bytes.len() {
            return Err(Incomplete::NoEnd);
        }
        if bytes[at] != 0xFF {
            // Garbage between segments; decoders skip to the next FF.
            at += 1;
            continue;
        }
        while at < bytes.len() && bytes[at] == 0xFF {
            at += 1;
        }
        let Some(&code) = bytes.get(at) else {
            return Err(Incomplete::NoEnd);
        };
        at += 1;
        match code {
            0xD9 => {
                return if scans > 0 {
                    Ok(())
                } else {
                    Err(Incomplete::NoScan)
                };
            }
            // Standalone markers without a length: TEM, RSTn, a stray SOI.
            0x01 | 0xD0..=0xD8 => {}
            // FF 00 outside a scan is no marker; skip it as decoders do.
            0x00 => {}
            _ => {
                let length = match bytes.get(at..at + 2) {
                    Some(&[hi, lo]) => usize::from(u16::from_be_bytes([hi, lo])),
                    _ => return Err(Incomplete::InSegment),
                };
                if length < 2 {
                    return Err(Incomplete::BadLength);
                }
                at += length;
                if at > bytes.len() {
                    return Err(Incomplete::InSegment);
                }
                if code == 0xDA {
                    scans += 1;
                    at = end_of_scan(bytes, at).ok_or(Incomplete::InScan)?;
                }
            }
        }
    }
}

/// Where the entropy-coded data starting at `from` ends: the offset of
/// the `FF` of the next real marker, `None` when the file ends first.
fn end_of_scan(bytes: &[u8], from: usize) -> Option<usize> {
    let mut at = from;
    loop {
        let ff = at + bytes.get(at..)?.iter().position(|&b| b == 0xFF)?;
        // Fill bytes: the last FF of a run is the one a marker code follows.
        let mut last = ff;
        while bytes.get(last + 1) == Some(&0xFF) {
            last += 1;
        }
        match *bytes.get(last + 1)? {
            // A stuffed data byte, or a restart marker inside the scan.
            0x00 | 0xD0..=0xD7 => at = last + 2,
            _ => return Some(last),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn jpeg(width: u32, height: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(width, height, |x, y| {
            image::Rgb([(x * 7) as u8, (y * 3) as u8, ((x ^ y) * 5) as u8])
        });
        let mut out = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut out),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
        out
    }

    /// `segment` (marker code and payload) inserted right after SOI.
    fn with_segment(jpeg: &[u8], code: u8, payload: &[u8]) -> Vec<u8> {
        let mut out = jpeg[..2].to_vec();
        out.extend_from_slice(&[0xFF, code]);
        out.extend_from_slice(&u16::try_from(payload.len() + 2).unwrap().to_be_bytes());
        out.extend_from_slice(payload);
        out.extend_from_slice(&jpeg[2..]);
        out
    }

    #[test]
    fn whole_files_pass_and_every_cut_fails() {
        let bytes = jpeg(40, 30);
        assert_eq!(check_complete(&bytes), Ok(()));
        for cut in 0..bytes.len() {
            assert!(check_complete(&bytes[..cut]).is_err(), "cut at {cut}");
        }
        let mut trailer = bytes.clone();
        trailer.extend_from_slice(b"\xFF\xD8 camera trailer");
        assert_eq!(check_complete(&trailer), Ok(()));
    }

    /// A comment holding a whole scan-and-end pair, then the file cut in
    /// its real scan: the old byte scan took the comment's pair.
    #[test]
    fn marker_bytes_inside_segments_are_not_the_image() {
        let bytes = jpeg(40, 30);
        let trap = with_segment(&bytes, 0xFE, b"\xFF\xDA\x00\x08 fake \xFF\xD9");
        assert_eq!(check_complete(&trap), Ok(()));
        let cut = &trap[..trap.len() - 40];
        assert_eq!(check_complete(cut), Err(Incomplete::InScan));
        // An APP1 (EXIF) segment holding a whole thumbnail JPEG.
        let exif = [b"Exif\0\0".as_slice(), &jpeg(8, 8)].concat();
        let camera = with_segment(&bytes, 0xE1, &exif);
        assert_eq!(check_complete(&camera), Ok(()));
        assert_eq!(
            check_complete(&camera[..camera.len() - 30]),
            Err(Incomplete::InScan)
        );
        assert_eq!(
            check_complete(&camera[..40]),
            Err(Incomplete::InSegment),
            "cut inside the EXIF segment"
        );
    }

    #[test]
    fn stuffing_restarts_and_fill_bytes_stay_inside_the_scan() {
        // SOI, SOS (length 2, no real header), data with FF 00, RST3,
        // FF FF fill then EOI.
        let file = b"\xFF\xD8\xFF\xDA\x00\x02\x12\xFF\x00\x34\xFF\xD3\x56\xFF\xFF\xD9";
        assert_eq!(check_complete(file), Ok(()));
        assert_eq!(check_complete(&file[..12]), Err(Incomplete::InScan));
        assert_eq!(check_complete(b"\xFF\xD8\xFF\xD9"), Err(Incomplete::NoScan));
        assert_eq!(
            check_complete(b"\xFF\xD8\xFF\xFE\x00\x01"),
            Err(Incomplete::BadLength)
        );
        assert_eq!(check_complete(b"GIF89a"), Err(Incomplete::NoStart));
    }
}
