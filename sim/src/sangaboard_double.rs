//! A simulated Sangaboard on a pseudo-terminal, moved by the simulator's stage model (backlash,
//! speed and acceleration included), so the agent's serial backend is tested over a real tty
//! and people can try it without a board.
//!
//! It follows the protocol facts of the firmware (v1.0.1): `\n`-terminated commands, `\r\n`
//! replies, `--END--` after multi-line replies. Every command gets one reply: `mr` answers
//! `done.` when queued (non-blocking, after `blocking_moves false`) or when finished (blocking,
//! the power-on default); `notify_on_stop` answers `done.` when the move ends, while other
//! commands (`stop`, `moving?`) keep being served; unknown commands get the firmware's help hint.

use std::fs::File;
use std::os::fd::OwnedFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use rustix::pty::{OpenptFlags, grantpt, openpt, ptsname, unlockpt};

use crate::fault::Fault;
use crate::realtime::RealtimeSim;
use bloodscan_microscope::hardware::serial::{LinePort, make_raw};
use bloodscan_microscope::hardware::{HardwareError, Steps3};

/// The firmware string the double answers `version` with.
pub const FIRMWARE: &str = "Sangaboard Firmware v1.0.1";

/// The board: a pty whose other end is at [`SangaboardDouble::path`].
#[derive(Debug)]
pub struct SangaboardDouble {
    port: LinePort,
    /// Held open so the master never reads EIO while no client has the tty open.
    slave: Option<OwnedFd>,
    path: PathBuf,
    sim: RealtimeSim,
    fault: Fault,
}

impl SangaboardDouble {
    /// Creates the pseudo-terminal (raw, 115200 8N1) in front of `sim`.
    pub fn open(sim: RealtimeSim, fault: Fault) -> Result<Self, HardwareError> {
        let io = |what: &str, e: rustix::io::Errno| HardwareError::Disconnected {
            device: "pseudo-terminal",
            message: format!("{what}: {e}"),
        };
        let master = openpt(OpenptFlags::RDWR | OpenptFlags::NOCTTY | OpenptFlags::CLOEXEC)
            .map_err(|e| io("openpt", e))?;
        grantpt(&master).map_err(|e| io("grantpt", e))?;
        unlockpt(&master).map_err(|e| io("unlockpt", e))?;
        let name = ptsname(&master, Vec::new()).map_err(|e| io("ptsname", e))?;
        let path = PathBuf::from(name.to_string_lossy().into_owned());
        let slave = rustix::fs::open(
            &path,
            rustix::fs::OFlags::RDWR | rustix::fs::OFlags::NOCTTY | rustix::fs::OFlags::CLOEXEC,
            rustix::fs::Mode::empty(),
        )
        .map_err(|e| io("opening the slave", e))?;
        // Echo would hand a client its own commands back as replies.
        for fd in [&slave, &master] {
            make_raw(fd, bloodscan_microscope::hardware::sangaboard::BAUD).map_err(|e| {
                HardwareError::Disconnected {
                    device: "pseudo-terminal",
                    message: format!("raw mode: {e}"),
                }
            })?;
        }
        Ok(Self {
            port: LinePort::from_file(File::from(master), "pseudo-terminal"),
            slave: Some(slave),
            path,
            sim,
            fault,
        })
    }

    /// The tty a client opens.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Serves commands until `stop` turns true (or the line is hung up by a fault).
    pub fn serve(mut self, stop: &AtomicBool) -> Result<(), HardwareError> {
        let mut board = Board {
            sim: self.sim.clone(),
            fault: self.fault,
            blocking: true,
            notify_pending: false,
            moves: 0,
            handshaken: false,
            origin: Steps3::default(),
        };
        while !stop.load(Ordering::SeqCst) {
            if board.notify_pending && !board.sim.is_moving() {
                board.notify_pending = false;
                self.port.write_raw(b"done.\r\n")?;
            }
            if board.fault == Fault::HangUpMidMove && board.moves > 0 && board.sim.is_moving() {
                tracing::warn!("fault: hanging up mid-move");
                board.sim.stop();
                self.slave = None;
                return Ok(());
            }
            // While a notification is due, wake when the move should end, not a tick later.
            let wait = if board.notify_pending {
                Duration::from_secs_f64(board.sim.move_left_s().clamp(0.0005, 0.005))
            } else {
                Duration::from_millis(5)
            };
            let line = match self.port.read_line(wait) {
                Ok(line) => line,
                Err(HardwareError::Timeout { .. }) => continue,
                Err(HardwareError::Disconnected { .. }) => {
                    std::thread::sleep(Duration::from_millis(20));
                    continue;
                }
                Err(e) => return Err(e),
            };
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            if board.fault == Fault::Silent && board.handshaken {
                continue;
            }
            let reply = board.handle(line);
            if !reply.is_empty() {
                self.port.write_raw(reply.as_bytes())?;
            }
        }
        Ok(())
    }
}

/// The firmware's state between commands.
struct Board {
    sim: RealtimeSim,
    fault: Fault,
    blocking: bool,
    notify_pending: bool,
    moves: u32,
    handshaken: bool,
    /// Where `zero` was last sent: positions are reported from here.
    origin: Steps3,
}

impl Board {
    /// The reply to one command, `\r\n`-terminated (empty for `notify_on_stop`, answered later).
    fn handle(&mut self, line: &str) -> String {
        let mut words = line.split_whitespace();
        let cmd = words.next().unwrap_or_default();
        let args: Vec<&str> = words.collect();
        let ints = || {
            args.iter()
                .map(|a| a.parse::<i64>())
                .collect::<Result<Vec<_>, _>>()
        };
        let reply = match (cmd, args.len()) {
            ("version", 0) => FIRMWARE.to_string(),
            ("list_modules", 0) => "Light Sensor: None\r\nLED: constant current\r\n--END--".into(),
            ("board", 0) => "Sangaboard v0.5".into(),
            ("blocking_moves", 1) => match args[0] {
                "true" | "false" => {
                    self.blocking = args[0] == "true";
                    self.handshaken = true;
                    "done.".into()
                }
                _ => HELP.into(),
            },
            ("blocking_moves?", 0) => self.blocking.to_string(),
            ("p?", 0) => {
                if self.fault == Fault::Garbage {
                    "\u{1}#?p 12x".into()
                } else {
                    let p = self.reported(self.sim.position());
                    format!("{} {} {}", p.x_steps, p.y_steps, p.z_steps)
                }
            }
            ("moving?", 0) => self.sim.is_moving().to_string(),
            ("mr", 3) => match ints() {
                Ok(d) => self.move_by(Steps3::new(d[0], d[1], d[2])),
                Err(_) => HELP.into(),
            },
            ("mrx" | "mry" | "mrz", 1) => match ints() {
                Ok(d) => {
                    let n = d[0];
                    self.move_by(match cmd {
                        "mrx" => Steps3::new(n, 0, 0),
                        "mry" => Steps3::new(0, n, 0),
                        _ => Steps3::z(n),
                    })
                }
                Err(_) => HELP.into(),
            },
            ("notify_on_stop", 0) => {
                self.notify_pending = true;
                return String::new();
            }
            ("stop", 0) => {
                self.sim.stop();
                "stopped".into()
            }
            ("release", 0) => "motors released".into(),
            ("zero", 0) => {
                self.origin = self.sim.position();
                "position reset to 0 0 0".into()
            }
            ("dt" | "ramp_time", 1) if ints().is_ok() => "done.".into(),
            _ => HELP.into(),
        };
        format!("{reply}\r\n")
    }

    fn reported(&self, p: Steps3) -> Steps3 {
        p.minus(self.origin)
            .plus(Steps3::z(self.fault.position_error_steps(self.moves)))
    }

    fn move_by(&mut self, d: Steps3) -> String {
        let here = self.sim.position();
        let target = here.plus(d);
        match self.sim.start_move_to(target) {
            Ok(()) => {}
            // The real board has no limits: a move beyond the model's travel stalls in place.
            Err(e) => {
                tracing::warn!(error = %e, "refusing a move the mechanism cannot make");
                return "done.".into();
            }
        }
        if d.z_steps.abs() + d.x_steps.abs() + d.y_steps.abs() > 100 {
            self.moves += 1;
        }
        if self.blocking {
            self.sim.wait_until_stopped(&|| false);
        }
        "done.".into()
    }
}

const HELP: &str = "Type 'help' for a list of commands.";

/// A board served on a thread of its own; stopped when dropped.
#[derive(Debug)]
pub struct Running {
    path: PathBuf,
    stop: std::sync::Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Running {
    /// The tty a client opens.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Opens a board in front of `sim` and serves it from a thread.
pub fn spawn(sim: RealtimeSim, fault: Fault) -> Result<Running, HardwareError> {
    let board = SangaboardDouble::open(sim, fault)?;
    let path = board.path().to_owned();
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let thread = std::thread::Builder::new()
        .name("sangaboard-double".into())
        .spawn(move || {
            if let Err(e) = board.serve(&flag) {
                tracing::error!(error = %e, "Sangaboard double stopped");
            }
        })
        .map_err(|e| HardwareError::Invalid(format!("thread: {e}")))?;
    Ok(Running {
        path,
        stop,
        thread: Some(thread),
    })
}
