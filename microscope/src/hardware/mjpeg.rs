//! An incremental parser of `multipart/x-mixed-replace` MJPEG streams, as the OpenFlexure
//! servers send them: parts separated by `--BOUNDARY`, each with headers (usually a
//! `Content-Length`) and one JPEG. Bytes go in as they arrive; whole frames come out.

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
            // No length: the frame runs to the next delimiter.
            None => match find(&self.buf[body..], &self.delimiter) {
                Some(i) => body + i,
                None if self.buf.len() - body > MAX_FRAME_BYTES => {
                    return Err(MjpegError::TooLarge(self.buf.len() - body));
                }
                None => return Ok(None),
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

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    if needle.is_empty() || haystack.len() < needle.len() {
        return None;
    }
    haystack.windows(needle.len()).position(|w| w == needle)
}

/// One part of a stream as a server writes it: delimiter, headers, the JPEG, CRLF.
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
    fn parts_without_a_length_end_at_the_next_delimiter() {
        let mut p = MjpegParser::new("b");
        p.push(b"--b\r\nContent-Type: image/jpeg\r\n\r\nJPEG1\r\n--b\r\n\r\nJPEG2\r\n--b");
        assert_eq!(p.next_frame().unwrap(), Some(b"JPEG1".to_vec()));
        assert_eq!(p.next_frame().unwrap(), Some(b"JPEG2".to_vec()));
        assert_eq!(p.next_frame().unwrap(), None);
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
