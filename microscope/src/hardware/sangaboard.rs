//! The stage driven directly over the Sangaboard's serial protocol (115200 8N1, one command per
//! `\n`, replies ending `\r\n`, multi-line replies ending `--END--`).
//!
//! The board knows only relative moves and no limits: absolute moves are `p?` then `mr`, the
//! travel is enforced here, every wait has a deadline after which the board is told to `stop`,
//! and a finished move whose reported position is not the target is an error, not a new truth.

use std::path::{Path, PathBuf};
use std::time::Duration;

use super::serial::LinePort;
use super::{HardwareError, Stage, Steps3, Travel};

const DEVICE: &str = "Sangaboard";
/// The board's serial speed.
pub const BAUD: u32 = 115_200;
/// How long a command's reply may take (the board answers in milliseconds).
const REPLY_TIMEOUT: Duration = Duration::from_secs(2);

/// Which firmware answered the handshake.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Firmware {
    /// `Sangaboard Firmware v1.x`: moves are made non-blocking at start-up.
    Sangaboard(String),
    /// `OpenFlexure Motor Board v0.5`: older, moves block until done.
    MotorBoard(String),
}

/// A stage on a Sangaboard.
#[derive(Debug)]
pub struct SangaboardStage {
    port: LinePort,
    path: PathBuf,
    firmware: Firmware,
    travel: Travel,
    /// Target of the move in flight, checked against the final position.
    target: Option<Steps3>,
    /// The position when the board last stood still, as it reported it. Only we move the
    /// board, so a move can be sent without first asking where it is: one round trip, not
    /// three, between the procedure's clock reading and the motors starting.
    at_rest: Option<Steps3>,
}

impl SangaboardStage {
    /// Opens the board at `path` (a tty), checks the firmware and turns blocking moves off.
    pub fn open(path: &Path, travel: Travel) -> Result<Self, HardwareError> {
        let port = LinePort::open(path, BAUD, DEVICE)?;
        let mut stage = Self {
            port,
            path: path.to_owned(),
            firmware: Firmware::MotorBoard(String::new()),
            travel,
            target: None,
            at_rest: None,
        };
        stage.handshake()?;
        Ok(stage)
    }

    /// What the board said it is.
    pub fn firmware(&self) -> &Firmware {
        &self.firmware
    }

    fn handshake(&mut self) -> Result<(), HardwareError> {
        // A board that was mid-reply when we opened it may still be talking.
        self.port.discard_input()?;
        let version = self.command("version")?;
        self.firmware = if version.starts_with("Sangaboard Firmware") {
            Firmware::Sangaboard(version)
        } else if version.starts_with("OpenFlexure Motor Board") {
            Firmware::MotorBoard(version)
        } else {
            return Err(protocol(format!("`version` answered {version:?}")));
        };
        let modules = self.multi_line("list_modules")?;
        tracing::info!(path = %self.path.display(), firmware = ?self.firmware, ?modules, "Sangaboard connected");
        if matches!(self.firmware, Firmware::Sangaboard(_)) {
            self.command("blocking_moves false")?;
        }
        Ok(())
    }

    /// Sends `cmd` and returns its one-line reply.
    fn command(&mut self, cmd: &str) -> Result<String, HardwareError> {
        // Anything unread is a late reply to an earlier, abandoned command.
        self.port.discard_input()?;
        self.port.write_line(cmd)?;
        let reply = self.port.read_line(REPLY_TIMEOUT)?;
        if reply.starts_with("Type 'help'") || reply.to_ascii_lowercase().starts_with("error") {
            return Err(protocol(format!("`{cmd}` refused: {reply:?}")));
        }
        Ok(reply)
    }

    /// Sends `cmd` and collects the lines before `--END--`.
    fn multi_line(&mut self, cmd: &str) -> Result<Vec<String>, HardwareError> {
        self.port.discard_input()?;
        self.port.write_line(cmd)?;
        let mut lines = Vec::new();
        loop {
            let line = self.port.read_line(REPLY_TIMEOUT)?;
            if line == "--END--" {
                return Ok(lines);
            }
            if lines.len() >= 64 {
                return Err(protocol(format!("`{cmd}` never ended its reply")));
            }
            lines.push(line);
        }
    }

    /// Tells the board to stop, best effort, and forgets the move. Waits for the replies that
    /// are owed (the stop's, and a pending `notify_on_stop`'s, in whichever order they come) so
    /// that neither arrives later as the answer to another command.
    fn halt(&mut self, notify_pending: bool) {
        self.target = None;
        self.at_rest = None;
        if let Err(e) = self.port.write_line("stop") {
            tracing::warn!(error = %e, "could not stop the Sangaboard");
            return;
        }
        for _ in 0..1 + usize::from(notify_pending) {
            if let Err(e) = self.port.read_line(REPLY_TIMEOUT) {
                tracing::warn!(error = %e, "no answer to `stop`");
                return;
            }
        }
    }
}

fn protocol(message: String) -> HardwareError {
    HardwareError::Protocol {
        device: DEVICE,
        message,
    }
}

/// Parses a `p?` reply: three integers.
pub fn parse_position(reply: &str) -> Result<Steps3, HardwareError> {
    let parts: Vec<i64> = reply
        .split_whitespace()
        .map(str::parse)
        .collect::<Result<_, _>>()
        .map_err(|_| protocol(format!("`p?` answered {reply:?}")))?;
    match parts[..] {
        [x, y, z] => Ok(Steps3::new(x, y, z)),
        _ => Err(protocol(format!("`p?` answered {reply:?}"))),
    }
}

impl Stage for SangaboardStage {
    fn position(&mut self) -> Result<Steps3, HardwareError> {
        let reply = self.command("p?")?;
        parse_position(&reply)
    }

    fn start_move_to(&mut self, target: Steps3) -> Result<(), HardwareError> {
        if let Some(axis) = self.travel.violation(target) {
            return Err(HardwareError::OutOfTravel { target, axis });
        }
        let here = match (self.target, self.at_rest) {
            (None, Some(here)) => here,
            _ => {
                if self.is_moving()? {
                    return Err(HardwareError::Busy);
                }
                self.position()?
            }
        };
        let d = target.minus(here);
        self.target = Some(target);
        self.at_rest = None;
        if d == Steps3::default() {
            self.at_rest = Some(here);
            return Ok(());
        }
        let reply = self.command(&format!("mr {} {} {}", d.x_steps, d.y_steps, d.z_steps))?;
        if reply != "done." {
            self.halt(false);
            return Err(protocol(format!("`mr` answered {reply:?}")));
        }
        Ok(())
    }

    fn is_moving(&mut self) -> Result<bool, HardwareError> {
        match self.command("moving?")?.as_str() {
            "true" => Ok(true),
            "false" => Ok(false),
            other => Err(protocol(format!("`moving?` answered {other:?}"))),
        }
    }

    fn wait_until_stopped(&mut self, timeout_s: f64) -> Result<Steps3, HardwareError> {
        if !(timeout_s.is_finite() && timeout_s >= 0.0) {
            return Err(HardwareError::Invalid(format!("timeout {timeout_s} s")));
        }
        self.port.discard_input()?;
        self.port.write_line("notify_on_stop")?;
        match self.port.read_line(Duration::from_secs_f64(timeout_s)) {
            Ok(reply) if reply == "done." => {}
            Ok(reply) => {
                self.halt(false);
                return Err(protocol(format!("`notify_on_stop` answered {reply:?}")));
            }
            Err(e) => {
                self.halt(true);
                return Err(e);
            }
        }
        let at = self.position()?;
        if let Some(target) = self.target.take()
            && at != target
        {
            return Err(protocol(format!(
                "the move to {target} ended at {at}: position contradicts the move"
            )));
        }
        self.at_rest = Some(at);
        Ok(at)
    }

    fn stop(&mut self) -> Result<Steps3, HardwareError> {
        self.target = None;
        self.at_rest = None;
        self.command("stop")?;
        let at = self.position()?;
        self.at_rest = Some(at);
        Ok(at)
    }

    fn travel(&self) -> Travel {
        self.travel
    }
}

impl Drop for SangaboardStage {
    fn drop(&mut self) {
        // Unpowered coils do not heat the stage between scans; best effort.
        let _ = self.port.write_line("release");
    }
}
