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

/// One line of operator input, parsed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum OperatorInput {
    Command(OperatorKind),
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
    /// `published` (sent to the processes) or `ignored` (unknown, or publishing failed).
    pub outcome: &'static str,
}

/// The launcher's end of the operator channel: the reader's receiver and the
/// publisher of `topics::OPERATOR`.
pub struct Operator {
    rx: mpsc::Receiver<OperatorInput>,
    publisher: Publisher<OperatorCommand>,
    _ctx: Context,
    eof: bool,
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
                OperatorInput::Unknown(line) => {
                    println!(
                        "{}: operator: unknown command {line:?} ignored (commands: {})",
                        self.label,
                        known_words()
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
