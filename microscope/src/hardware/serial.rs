//! A line-oriented serial port with deadlines: raw 8N1 termios on a tty, `poll` for every read,
//! so no call can block for longer than it was given and a hang-up is seen as one.

use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::AsFd;
use std::path::Path;
use std::time::{Duration, Instant};

use rustix::event::{PollFd, PollFlags, poll};
use rustix::termios::{self, OptionalActions, SpecialCodeIndex};

use super::HardwareError;

/// Longest line accepted; anything longer is garbage, not a reply.
const MAX_LINE_BYTES: usize = 4096;

/// One end of a serial link, read and written in `\n`-terminated lines.
#[derive(Debug)]
pub struct LinePort {
    file: File,
    pending: Vec<u8>,
    device: &'static str,
}

impl LinePort {
    /// Opens the tty at `path` raw, 8N1, at `baud`.
    pub fn open(path: &Path, baud: u32, device: &'static str) -> Result<Self, HardwareError> {
        use std::os::unix::fs::OpenOptionsExt;
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            // Never become the controlling terminal of the agent.
            .custom_flags(rustix::fs::OFlags::NOCTTY.bits() as i32)
            .open(path)
            .map_err(|e| HardwareError::Disconnected {
                device,
                message: format!("opening {}: {e}", path.display()),
            })?;
        make_raw(&file, baud).map_err(|e| HardwareError::Disconnected {
            device,
            message: format!("configuring {}: {e}", path.display()),
        })?;
        Ok(Self::from_file(file, device))
    }

    /// Wraps an already configured file descriptor (a pty master, say).
    pub fn from_file(file: File, device: &'static str) -> Self {
        Self {
            file,
            pending: Vec::new(),
            device,
        }
    }

    /// Writes `line` and its `\n`.
    pub fn write_line(&mut self, line: &str) -> Result<(), HardwareError> {
        self.write_raw(format!("{line}\n").as_bytes())
    }

    /// Writes bytes as they are.
    pub fn write_raw(&mut self, bytes: &[u8]) -> Result<(), HardwareError> {
        self.file
            .write_all(bytes)
            .and_then(|()| self.file.flush())
            .map_err(|e| self.disconnected(&e))
    }

    /// The next line (without `\r\n`), waiting at most `timeout`.
    pub fn read_line(&mut self, timeout: Duration) -> Result<String, HardwareError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(end) = self.pending.iter().position(|&b| b == b'\n') {
                let mut line: Vec<u8> = self.pending.drain(..=end).collect();
                line.pop();
                if line.last() == Some(&b'\r') {
                    line.pop();
                }
                return String::from_utf8(line).map_err(|_| HardwareError::Protocol {
                    device: self.device,
                    message: "a reply that is not text".into(),
                });
            }
            if self.pending.len() > MAX_LINE_BYTES {
                self.pending.clear();
                return Err(HardwareError::Protocol {
                    device: self.device,
                    message: format!("a line longer than {MAX_LINE_BYTES} bytes"),
                });
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(HardwareError::Timeout {
                    device: self.device,
                    timeout_s: timeout.as_secs_f64(),
                });
            }
            self.fill(left)?;
        }
    }

    /// Reads whatever arrives within `timeout` into the buffer; `Ok(false)` if nothing did.
    pub fn fill(&mut self, timeout: Duration) -> Result<bool, HardwareError> {
        let ts = rustix::time::Timespec {
            tv_sec: timeout.as_secs() as _,
            tv_nsec: timeout.subsec_nanos() as _,
        };
        let mut fds = [PollFd::new(&self.file, PollFlags::IN)];
        match poll(&mut fds, Some(&ts)) {
            Ok(0) => return Ok(false),
            Ok(_) => {}
            Err(rustix::io::Errno::INTR) => return Ok(false),
            Err(e) => return Err(self.disconnected(&e.into())),
        }
        let revents = fds[0].revents();
        if !revents.contains(PollFlags::IN)
            && revents.intersects(PollFlags::HUP | PollFlags::ERR | PollFlags::NVAL)
        {
            return Err(HardwareError::Disconnected {
                device: self.device,
                message: "the line hung up".into(),
            });
        }
        let mut chunk = [0u8; 1024];
        match self.file.read(&mut chunk) {
            Ok(0) => Err(HardwareError::Disconnected {
                device: self.device,
                message: "end of file".into(),
            }),
            Ok(n) => {
                self.pending.extend_from_slice(&chunk[..n]);
                Ok(true)
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => Ok(false),
            Err(e) => Err(self.disconnected(&e)),
        }
    }

    /// Drops anything unread (a late reply to an earlier command).
    pub fn discard_input(&mut self) -> Result<(), HardwareError> {
        self.pending.clear();
        while self.fill(Duration::ZERO)? {}
        self.pending.clear();
        Ok(())
    }

    fn disconnected(&self, e: &std::io::Error) -> HardwareError {
        HardwareError::Disconnected {
            device: self.device,
            message: e.to_string(),
        }
    }
}

/// Raw mode (no echo, no line editing, no CR/LF translation), 8 data bits, no parity, one stop
/// bit, at `baud`.
pub fn make_raw(fd: impl AsFd, baud: u32) -> std::io::Result<()> {
    let mut t = termios::tcgetattr(&fd)?;
    t.make_raw();
    t.control_modes -= termios::ControlModes::PARENB | termios::ControlModes::CSTOPB;
    t.control_modes |=
        termios::ControlModes::CS8 | termios::ControlModes::CREAD | termios::ControlModes::CLOCAL;
    t.special_codes[SpecialCodeIndex::VMIN] = 1;
    t.special_codes[SpecialCodeIndex::VTIME] = 0;
    t.set_speed(baud)?;
    termios::tcsetattr(&fd, OptionalActions::Now, &t)?;
    Ok(())
}
