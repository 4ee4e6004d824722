//! Misbehaviours the device doubles can be told to show, so the agent's handling of broken
//! hardware is tested over real ttys and sockets.

/// A device fault (`--fault`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Fault {
    /// A healthy board.
    #[default]
    None,
    /// Answers the handshake, then nothing at all.
    Silent,
    /// Answers position queries with noise.
    Garbage,
    /// Hangs up in the middle of the first move of more than 100 steps.
    HangUpMidMove,
    /// Its step counter slips 500 z steps with every move, so positions contradict moves.
    WrongPosition,
}

impl std::str::FromStr for Fault {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s {
            "none" => Fault::None,
            "silent" => Fault::Silent,
            "garbage" => Fault::Garbage,
            "hang-up-mid-move" => Fault::HangUpMidMove,
            "wrong-position" => Fault::WrongPosition,
            other => {
                return Err(format!(
                    "unknown fault {other:?}: none, silent, garbage, hang-up-mid-move or wrong-position"
                ));
            }
        })
    }
}

impl Fault {
    /// The error the device adds to the z it reports after `moves` moves.
    pub fn position_error_steps(self, moves: u32) -> i64 {
        match self {
            Fault::WrongPosition => 500 * i64::from(moves),
            _ => 0,
        }
    }
}
