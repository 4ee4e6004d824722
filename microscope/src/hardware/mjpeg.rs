//! An incremental parser of `multipart/x-mixed-replace` MJPEG streams, as the OpenFlexure
//! servers send them: parts separated by `--BOUNDARY`, each with headers and one JPEG. Bytes go
//! in as they arrive; whole frames come out the moment they are whole.
//!
//! The v2 server sends a `Content-Length`; LabThings-FastAPI (v3) sends none. Waiting for the next
//! delimiter would hold every frame back by one frame interval (100–500 ms at the stream's 2–10
//! fps), which is the time the JPEG-size autofocus reads as z. So without a length, the end of a
//! frame is found in the JPEG itself: its segments are walked by their lengths, entropy-coded
//! data is scanned for a marker, and the frame ends at the EOI marker (an EOI inside an EXIF
//! thumbnail sits inside a length-delimited segment and is skipped).

use thiserror::Error;

/// Largest frame accepted (a full-resolution still is ~5 MB; a preview frame far less).
pub const MAX_FRAME_BYTES: usize = 16 * 1024 * 1024;
/// Largest part header block accepted.
const MAX_HEADER_BYTES: usize = 8 * 1024;

/// What makes a stream unreadable.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum MjpegError {
    /// The response is not a multipart stream.
    #[error("not a multipart stream: content type {0:?}")]
    NotMultipart(String),
    /// A part's headers are malformed.
    #[error("bad part header: {0}")]
    BadHeader(String),
    /// A part is larger than [`MAX_FRAME_BYTES`].
    #[error("a frame of {0} bytes exceeds the limit")]
    TooLarge(usize),
}

/// The boundary named by a `Content-Type: multipart/x-mixed-replace; boundary=…` header.
pub fn boundary_of(content_type: &str) -> Result<String, MjpegError> {
    let lower = content_type.to_ascii_lowercase();
    if !lower.starts_with("multipart/") {
        return Err(MjpegError::NotMultipart(content_type.into()));
    }
    content_type
        .split(';')
        .filter_map(|p| p.trim().split_once('='))
        .find(|(k, _)| k.trim().eq_ignore_ascii_case("boundary"))
        .map(|(_, v)| {
            let v = v.trim().trim_matches('"');
            // Some servers put the leading dashes in the parameter too.
            v.strip_prefix("--").unwrap_or(v).to_string()
        })
        .filter(|b| !b.is_empty())
        .ok_or_else(|| MjpegError::NotMultipart(content_type.into()))
}

/// Splits a byte stream into JPEG frames.
#[derive(Debug)]
pub struct MjpegParser {
    delimiter: Vec<u8>,
    buf: Vec<u8>,
}

impl MjpegParser {
    /// A parser for parts delimited by `--boundary`.
    pub fn new(boundary: &str) -> Self {
        Self {
            delimiter: format!("--{boundary}").into_bytes(),
            buf: Vec::new(),
        }
    }

    /// Adds bytes as they arrive.
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// The next whole frame, if one has arrived.
    pub fn next_frame(&mut self) -> Result<Option<Vec<u8>>, MjpegError> {
        let Some(start) = find(&self.buf, &self.delimiter) else {
            // Keep a tail that may hold the start of a delimiter.
            let keep = self.delimiter.len();
            if self.buf.len() > keep {
                self.buf.drain(..self.buf.len() - keep);
            }
            return Ok(None);
        };
        let after = start + self.delimiter.len();
        let Some(header_end) = find(&self.buf[after..], b"\r\n\r\n") else {
            if self.buf.len() - after > MAX_HEADER_BYTES {
                return Err(MjpegError::BadHeader("no end of headers".into()));
            }
            return Ok(None);
        };
        let headers = String::from_utf8_lossy(&self.buf[after..after + header_end]).into_owned();
        let body = after + header_end + 4;
        let length = headers
            .lines()
            .filter_map(|l| l.split_once(':'))
            .find(|(k, _)| k.trim().eq_ignore_ascii_case("content-length"))
            .map(|(_, v)| {
                v.trim()
                    .parse::<usize>()
                    .map_err(|_| MjpegError::BadHeader(format!("Content-Length {:?}", v.trim())))
            })
            .transpose()?;
        let end = match length {
            Some(n) if n > MAX_FRAME_BYTES => return Err(MjpegError::TooLarge(n)),
            Some(n) if self.buf.len() >= body + n => body + n,
            Some(_) => return Ok(None),
            // No length: the frame ends at its JPEG's EOI, or (not a JPEG) at the next delimiter.
            None => match jpeg_end(&self.buf[body..]) {
                JpegEnd::At(n) => body + n,
                JpegEnd::NotYet if self.buf.len() - body > MAX_FRAME_BYTES => {
                    return Err(MjpegError::TooLarge(self.buf.len() - body));
                }
                JpegEnd::NotYet => return Ok(None),
                JpegEnd::NotJpeg => match find(&self.buf[body..], &self.delimiter) {
                    Some(i) => body + i,
                    None if self.buf.len() - body > MAX_FRAME_BYTES => {
                        return Err(MjpegError::TooLarge(self.buf.len() - body));
                    }
                    None => return Ok(None),
                },
            },
        };
        let mut frame = self.buf[body..end].to_vec();
        if length.is_none() {
            while frame.last().is_some_and(|b| *b == b'\n' || *b == b'\r') {
                frame.pop();
            }
        }
        self.buf.drain(..end);
        Ok(Some(frame))
    }
}

/// Where a JPEG that starts a buffer ends, as far as the buffer shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum JpegEnd {
    /// It ends after this many bytes (its EOI included).
    At(usize),
    /// Its end has not arrived yet.
    NotYet,
    /// The buffer does not hold a well-formed JPEG.
    NotJpeg,
}

/// Finds the end of the JPEG at the start of `b` by walking its segments: markers with a length
/// are skipped whole, and after each start of scan the entropy-coded data runs to the next marker
/// that is neither a stuffed `FF 00` nor a restart marker.
fn jpeg_end(b: &[u8]) -> JpegEnd {
    match b {
        [] | [0xff] => return JpegEnd::NotYet,
        [0xff, 0xd8, ..] => {}
        _ => return JpegEnd::NotJpeg,
    }
    let mut i = 2;
    loop {
        // A marker: FF, any fill FFs, then its code.
        let Some(&ff) = b.get(i) else {
            return JpegEnd::NotYet;
        };
        if ff != 0xff {
            return JpegEnd::NotJpeg;
        }
        while b.get(i + 1) == Some(&0xff) {
            i += 1;
        }
        let Some(&code) = b.get(i + 1) else {
            return JpegEnd::NotYet;
        };
        i += 2;
        match code {
            0xd9 => return JpegEnd::At(i),
            // Markers without a length.
            0x01 | 0xd0..=0xd7 => continue,
            0x00 | 0xd8 => return JpegEnd::NotJpeg,
            _ => {}
        }
        let (Some(&hi), Some(&lo)) = (b.get(i), b.get(i + 1)) else {
            return JpegEnd::NotYet;
        };
        let len = usize::from(u16::from_be_bytes([hi, lo]));
        if len < 2 {
            return JpegEnd::NotJpeg;
        }
        i += len;
        if code == 0xda {
            // Entropy-coded data up to the next real marker.
            loop {
                let Some(at) = b
                    .get(i..)
                    .and_then(|rest| rest.iter().position(|&x| x == 0xff))
                else {
                    return JpegEnd::NotYet;
                };
                i += at;
                match b.get(i + 1) {
                    None => return JpegEnd::NotYet,
                    Some(0x00 | 0xd0..=0xd7 | 0xff) => i += 1,
                    Some(_) => break,
                }
            }
        }
    }
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    if needle.is_empty() || haystack.len() < needle.len() {
        return None;
    }
    haystack.windows(needle.len()).position(|w| w == needle)
}

/// One part as LabThings-FastAPI (the v3 server) writes it: delimiter, a content type and no
/// length, the JPEG, CRLF.
pub fn encode_part_without_length(boundary: &str, jpeg: &[u8]) -> Vec<u8> {
    let mut part = format!("--{boundary}\r\nContent-Type: image/jpeg\r\n\r\n").into_bytes();
    part.extend_from_slice(jpeg);
    part.extend_from_slice(b"\r\n");
    part
}

/// One part of a stream as the v2 server writes it: delimiter, headers with the length, the
/// JPEG, CRLF.
pub fn encode_part(boundary: &str, jpeg: &[u8]) -> Vec<u8> {
    let mut part = format!(
        "--{boundary}\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\n\r\n",
        jpeg.len()
    )
    .into_bytes();
    part.extend_from_slice(jpeg);
    part.extend_from_slice(b"\r\n");
    part
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stream(frames: &[&[u8]]) -> Vec<u8> {
        frames
            .iter()
            .flat_map(|f| encode_part("frame", f))
            .collect()
    }

    #[test]
    fn frames_come_out_whole_however_the_bytes_are_split() {
        let frames: [&[u8]; 3] = [
            b"\xff\xd8one\xff\xd9",
            b"\xff\xd8two--fr\xff\xd9",
            b"\xff\xd8",
        ];
        let bytes = stream(&frames);
        for chunk in [1, 3, 7, bytes.len()] {
            let mut p = MjpegParser::new("frame");
            let mut out = Vec::new();
            for c in bytes.chunks(chunk) {
                p.push(c);
                while let Some(f) = p.next_frame().unwrap() {
                    out.push(f);
                }
            }
            assert_eq!(out, frames.map(<[u8]>::to_vec), "chunk {chunk}");
        }
    }

    #[test]
    fn parts_without_a_length_that_are_not_jpegs_end_at_the_next_delimiter() {
        let mut p = MjpegParser::new("b");
        p.push(b"--b\r\nContent-Type: image/jpeg\r\n\r\nJPEG1\r\n--b\r\n\r\nJPEG2\r\n--b");
        assert_eq!(p.next_frame().unwrap(), Some(b"JPEG1".to_vec()));
        assert_eq!(p.next_frame().unwrap(), Some(b"JPEG2".to_vec()));
        assert_eq!(p.next_frame().unwrap(), None);
    }

    /// A small JPEG-shaped byte string: SOI, an APP1 holding a thumbnail's EOI, a DQT, an SOS
    /// whose entropy data holds stuffed bytes, a restart marker and fill, then EOI.
    fn jpeg_like() -> Vec<u8> {
        let mut j = vec![0xff, 0xd8];
        j.extend_from_slice(&[0xff, 0xe1, 0x00, 0x08, 0xff, 0xd8, 0xff, 0xd9, 0x00, 0x00]);
        j.extend_from_slice(&[0xff, 0xdb, 0x00, 0x04, 0x01, 0x02]);
        j.extend_from_slice(&[0xff, 0xda, 0x00, 0x03, 0x01]);
        j.extend_from_slice(&[
            0x12, 0xff, 0x00, 0x34, 0xff, 0xd0, 0x56, 0xff, 0xff, 0x00, 0x78,
        ]);
        j.extend_from_slice(&[0xff, 0xd9]);
        j
    }

    #[test]
    fn a_part_without_a_length_is_released_at_its_eoi_before_the_next_part() {
        let jpeg = jpeg_like();
        let mut bytes = b"--frame\r\nContent-Type: image/jpeg\r\n\r\n".to_vec();
        bytes.extend_from_slice(&jpeg);
        // Byte by byte: the frame must come out on its last byte, with nothing after it yet.
        let mut p = MjpegParser::new("frame");
        for (k, byte) in bytes.iter().enumerate() {
            p.push(std::slice::from_ref(byte));
            let got = p.next_frame().unwrap();
            if k + 1 < bytes.len() {
                assert_eq!(got, None, "released early at byte {k}");
            } else {
                assert_eq!(got, Some(jpeg.clone()));
            }
        }
        p.push(b"\r\n--frame\r\nContent-Type: image/jpeg\r\n\r\n");
        p.push(&jpeg);
        assert_eq!(p.next_frame().unwrap(), Some(jpeg.clone()));
    }

    #[test]
    fn real_encoder_output_ends_where_the_file_ends() {
        for (w, h) in [(16usize, 16usize), (320, 240)] {
            let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 37 % 251) as u8).collect();
            let mut jpeg = Vec::new();
            jpeg_encoder::Encoder::new(&mut jpeg, 90)
                .encode(&rgb, w as u16, h as u16, jpeg_encoder::ColorType::Rgb)
                .unwrap();
            assert_eq!(jpeg_end(&jpeg), JpegEnd::At(jpeg.len()), "{w}x{h}");
            assert_eq!(jpeg_end(&jpeg[..jpeg.len() - 1]), JpegEnd::NotYet);
        }
        assert_eq!(jpeg_end(b"GIF89a"), JpegEnd::NotJpeg);
    }

    #[test]
    fn bad_streams_are_errors() {
        let mut p = MjpegParser::new("frame");
        p.push(b"--frame\r\nContent-Length: many\r\n\r\n");
        assert!(matches!(p.next_frame(), Err(MjpegError::BadHeader(_))));
        let mut p = MjpegParser::new("frame");
        p.push(b"--frame\r\nContent-Length: 99999999999\r\n\r\n");
        assert!(matches!(p.next_frame(), Err(MjpegError::TooLarge(_))));
        assert!(boundary_of("image/jpeg").is_err());
        assert_eq!(
            boundary_of("multipart/x-mixed-replace; boundary=\"--frame\"").unwrap(),
            "frame"
        );
        assert_eq!(
            boundary_of("multipart/x-mixed-replace;boundary=frame").unwrap(),
            "frame"
        );
    }
}
