//! The operator's commands: lines typed on the launcher's stdin, published on the
//! shared-memory topic `topics::OPERATOR` for the processes that act on them
//! (docs/design.md §5, §6).
//!
//! - [`parse_line`]: one line → an [`OperatorInput`] (`reset`, `abort`, `kill`; case
//!   and surrounding blanks ignored; a blank line is nothing; anything else is
//!   `Unknown`, which the caller reports and ignores);
//! - [`spawn_stdin_reader`] / [`spawn_reader`]: a normal-priority thread that reads
//!   lines and sends each parsed input on a channel; at end of input it sends
//!   [`OperatorInput::Eof`] once and ends (EOF changes nothing else: a launcher
//!   started without a terminal keeps running);
//! - [`Operator`]: the launcher side: drains the channel, publishes each command
//!   (one [`OperatorCommand`] per line, `header.seq` numbering them), prints one line
//!   per input, and keeps the log for the report ([`OperatorEntry`]).
//!
//! Reuse (`incline fly`'s session): call [`spawn_reader`] with a parser of your own
//! words, or extend [`OperatorKind`] (runtime/src/msg.rs) and [`parse_line`].

use std::io::BufRead;
use std::sync::mpsc;

use incline_runtime::ipc::{Context, IpcError, Publisher};
use incline_runtime::msg::{topics, OperatorCommand, OperatorKind};
use serde::Serialize;

/// `incline fly`'s interactive session's own words (the launcher acts on them;
/// nothing is published).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SessionCommand {
    /// Fly the landing (from the tethered hover).
    Land,
    /// Fly the takeoff (from the slope).
    Takeoff,
    /// End the session: at once on the ground with the motors off, else after the
    /// mission's abort is flown (as Ctrl-C).
    Quit,
}

impl SessionCommand {
    pub const ALL: [SessionCommand; 3] = [Self::Land, Self::Takeoff, Self::Quit];

    pub fn word(self) -> &'static str {
        match self {
            Self::Land => "land",
            Self::Takeoff => "takeoff",
            Self::Quit => "quit",
        }
    }
}

/// One line of operator input, parsed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum OperatorInput {
    Command(OperatorKind),
    /// A session word ([`parse_session_line`] only).
    Session(SessionCommand),
    /// A line that is no command (trimmed): reported, ignored.
    Unknown(String),
    /// The end of the input (sent once, last).
    Eof,
}

/// `reset`, `abort`, `kill` (any case, blanks around ignored); `None` for a blank line.
pub fn parse_line(line: &str) -> Option<OperatorInput> {
    let word = line.trim();
    if word.is_empty() {
        return None;
    }
    let lower = word.to_ascii_lowercase();
    Some(
        OperatorKind::ALL
            .into_iter()
            .find(|k| k.word() == lower)
            .map_or_else(
                || OperatorInput::Unknown(word.to_string()),
                OperatorInput::Command,
            ),
    )
}

/// [`parse_line`] plus the session's `land`, `takeoff` (also `take off`) and `quit`
/// (any case).
pub fn parse_session_line(line: &str) -> Option<OperatorInput> {
    let lower = line.trim().to_ascii_lowercase();
    let word = if lower == "take off" {
        "takeoff"
    } else {
        lower.as_str()
    };
    SessionCommand::ALL
        .into_iter()
        .find(|c| c.word() == word)
        .map(OperatorInput::Session)
        .or_else(|| parse_line(line))
}

/// [`spawn_reader`] on the process's stdin with [`parse_session_line`].
pub fn spawn_session_stdin_reader() -> mpsc::Receiver<OperatorInput> {
    spawn_reader(
        std::io::BufReader::new(std::io::stdin()),
        parse_session_line,
        OperatorInput::Eof,
    )
}

/// The words [`parse_line`] knows, for messages: `reset, abort, kill`.
pub fn known_words() -> String {
    OperatorKind::ALL
        .iter()
        .map(|k| k.word())
        .collect::<Vec<_>>()
        .join(", ")
}

/// Reads `input` line by line on a thread of its own, sending `parse(line)` (when
/// `Some`) on the returned channel, then [`OperatorInput::Eof`]. The thread ends at
/// end of input, on a read error, or when the receiver is dropped.
pub fn spawn_reader<R, T, F>(input: R, parse: F, eof: T) -> mpsc::Receiver<T>
where
    R: BufRead + Send + 'static,
    T: Send + 'static,
    F: Fn(&str) -> Option<T> + Send + 'static,
{
    let (tx, rx) = mpsc::channel();
    let _ = std::thread::Builder::new()
        .name("operator-input".into())
        .spawn(move || {
            for line in input.lines() {
                let Ok(line) = line else { break };
                if let Some(x) = parse(&line) {
                    if tx.send(x).is_err() {
                        return;
                    }
                }
            }
            let _ = tx.send(eof);
        });
    rx
}

/// [`spawn_reader`] on the process's stdin with [`parse_line`].
pub fn spawn_stdin_reader() -> mpsc::Receiver<OperatorInput> {
    spawn_reader(
        std::io::BufReader::new(std::io::stdin()),
        parse_line,
        OperatorInput::Eof,
    )
}

/// One operator input as the report lists it.
#[derive(Clone, Debug, Serialize)]
pub struct OperatorEntry {
    /// Mission time when the launcher took it, s (negative: before the start).
    pub at_s: f64,
    /// The word typed (or the unknown line).
    pub input: String,
    /// `published` (sent to the processes), `ignored` (unknown, or publishing
    /// failed) or `session` (a word of `incline fly`'s session, acted on by it).
    pub outcome: &'static str,
}

/// The launcher's end of the operator channel: the reader's receiver and the
/// publisher of `topics::OPERATOR`.
pub struct Operator {
    rx: mpsc::Receiver<OperatorInput>,
    publisher: Publisher<OperatorCommand>,
    _ctx: Context,
    eof: bool,
    /// Session words taken and not yet handed out ([`Operator::take_session`]).
    session: Vec<SessionCommand>,
    /// Whether session words are expected (else they would not parse anyway).
    pub session_words: bool,
    pub log: Vec<OperatorEntry>,
    /// What its lines start with (the launcher's name).
    pub label: &'static str,
}

impl std::fmt::Debug for Operator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Operator").field("log", &self.log).finish()
    }
}

impl Operator {
    /// Publishes on the `operator` topic of the run `prefix` what `rx` brings
    /// (create it on the thread that polls it: the publisher is not `Send`).
    pub fn new(prefix: &str, rx: mpsc::Receiver<OperatorInput>) -> Result<Operator, IpcError> {
        let ctx = Context::with_name(prefix, "operator")?;
        Ok(Operator {
            rx,
            publisher: ctx.publisher_for(topics::OPERATOR)?,
            _ctx: ctx,
            eof: false,
            session: Vec::new(),
            session_words: false,
            log: Vec::new(),
            label: "incline up",
        })
    }

    /// Handles every input waiting (never blocks); `at_s` is the mission time for
    /// the log. Returns the commands published.
    pub fn poll(&mut self, at_s: f64) -> Vec<OperatorKind> {
        let mut published = Vec::new();
        while let Ok(input) = self.rx.try_recv() {
            match input {
                OperatorInput::Command(kind) => {
                    if self.publish(kind, at_s, kind.word()) {
                        published.push(kind);
                    }
                }
                OperatorInput::Session(c) => {
                    self.log.push(OperatorEntry {
                        at_s,
                        input: c.word().into(),
                        outcome: "session",
                    });
                    self.session.push(c);
                }
                OperatorInput::Unknown(line) => {
                    let words = if self.session_words {
                        format!("land, takeoff, quit, {}", known_words())
                    } else {
                        known_words()
                    };
                    println!(
                        "{}: operator: unknown command {line:?} ignored (commands: {words})",
                        self.label,
                    );
                    self.log.push(OperatorEntry {
                        at_s,
                        input: line,
                        outcome: "ignored",
                    });
                }
                OperatorInput::Eof => self.eof = true,
            }
        }
        published
    }

    /// Publishes `kind` on behalf of `input` (a typed word, or `ctrl-c` for the
    /// launcher's own abort on SIGINT), prints and logs it; true when published.
    pub fn publish(&mut self, kind: OperatorKind, at_s: f64, input: &str) -> bool {
        let ok = self.publisher.publish(OperatorCommand::new(kind)).is_ok();
        println!(
            "{}: operator: {} at t = {at_s:.2} s{}",
            self.label,
            kind.word(),
            if ok {
                ""
            } else {
                " NOT published (shared memory error)"
            }
        );
        self.log.push(OperatorEntry {
            at_s,
            input: input.into(),
            outcome: if ok { "published" } else { "ignored" },
        });
        ok
    }

    /// The session words taken since the last call, in order.
    pub fn take_session(&mut self) -> Vec<SessionCommand> {
        std::mem::take(&mut self.session)
    }

    /// True once the input ended.
    pub fn input_ended(&self) -> bool {
        self.eof
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_parse_to_commands_unknown_or_nothing() {
        assert_eq!(
            parse_line("reset"),
            Some(OperatorInput::Command(OperatorKind::ResetBridge))
        );
        assert_eq!(
            parse_line("  KILL \r"),
            Some(OperatorInput::Command(OperatorKind::Kill))
        );
        assert_eq!(
            parse_line("abort"),
            Some(OperatorInput::Command(OperatorKind::Abort))
        );
        assert_eq!(parse_line("   "), None);
        assert_eq!(
            parse_line(" arm now "),
            Some(OperatorInput::Unknown("arm now".into()))
        );
        assert_eq!(known_words(), "reset, abort, kill");
        assert_eq!(
            parse_session_line(" Take Off "),
            Some(OperatorInput::Session(SessionCommand::Takeoff))
        );
        assert_eq!(
            parse_session_line("quit"),
            Some(OperatorInput::Session(SessionCommand::Quit))
        );
        assert_eq!(
            parse_session_line("abort"),
            Some(OperatorInput::Command(OperatorKind::Abort))
        );
        assert_eq!(
            parse_line("land"),
            Some(OperatorInput::Unknown("land".into()))
        );
    }

    #[test]
    fn the_reader_sends_every_line_then_eof_once() {
        let input = std::io::Cursor::new("reset\n\nbogus\nkill\n");
        let rx = spawn_reader(input, parse_line, OperatorInput::Eof);
        let got: Vec<OperatorInput> = rx.iter().collect();
        assert_eq!(
            got,
            vec![
                OperatorInput::Command(OperatorKind::ResetBridge),
                OperatorInput::Unknown("bogus".into()),
                OperatorInput::Command(OperatorKind::Kill),
                OperatorInput::Eof,
            ]
        );
    }
}
