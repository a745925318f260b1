//! `kgrl operator`: the human in the loop (thesis §4.3) from a terminal. Reads one command per
//! line from standard input and puts it as a protocol `Command` on `<prefix>/agent/<id>/command`
//! (`--agent ID`) or `<prefix>/command` (all agents; training pause/resume always goes there, the
//! learner listens on it).
//!
//! | line | command |
//! |---|---|
//! | `s`, `start` | `Start` (also clears an e-stop) |
//! | `x`, `stop` | `Stop` after the current episode |
//! | `e`, `estop` | `EStop`: end the episode at once, command nothing until `start` |
//! | `p`, `pause` / `r`, `resume` | `PauseTraining(true / false)` |
//! | `label EPISODE success\|failure` | `Label` |
//! | `reward EPISODE VALUE` | `ManualReward` |
//! | `d`, `discard` | `Discard` (demonstration recording: throw the current one away) |
//! | `q`, `quit` | leave |
//!
//! A line that is not a command gets an error naming it and the tool goes on.

use anyhow::{bail, Context};
use kgrl_protocol::{encode, Body, Command, CommandKind, CommandTarget, Envelope, Header, KeySpace};

/// One parsed input line.
#[derive(Debug, Clone, PartialEq)]
pub enum OperatorLine {
    Send(CommandKind),
    Quit,
    Empty,
}

/// Parses one line of operator input.
pub fn parse_line(line: &str) -> anyhow::Result<OperatorLine> {
    let words: Vec<&str> = line.split_whitespace().collect();
    let Some(&first) = words.first() else { return Ok(OperatorLine::Empty) };
    let episode = |w: Option<&&str>| -> anyhow::Result<u64> {
        let w = w.context("missing the episode number")?;
        w.parse().with_context(|| format!("episode `{w}` is not a non-negative integer"))
    };
    let kind = match first.to_ascii_lowercase().as_str() {
        "s" | "start" => CommandKind::Start,
        "x" | "stop" => CommandKind::Stop,
        "e" | "estop" | "e-stop" => CommandKind::EStop,
        "d" | "discard" => CommandKind::Discard,
        "p" | "pause" => CommandKind::PauseTraining(true),
        "r" | "resume" => CommandKind::PauseTraining(false),
        "q" | "quit" | "exit" => return Ok(OperatorLine::Quit),
        "label" => {
            let episode_id = episode(words.get(1))?;
            let success = match words.get(2).map(|w| w.to_ascii_lowercase()) {
                Some(w) if w == "success" || w == "1" => true,
                Some(w) if w == "failure" || w == "0" => false,
                other => bail!("label needs `success` or `failure`, got {:?}", other.unwrap_or_default()),
            };
            CommandKind::Label { episode_id, success }
        }
        "reward" => {
            let episode_id = episode(words.get(1))?;
            let w = words.get(2).context("reward needs a value")?;
            let reward: f64 = w.parse().with_context(|| format!("reward `{w}` is not a number"))?;
            if !reward.is_finite() {
                bail!("reward must be finite, got {reward}");
            }
            CommandKind::ManualReward { episode_id, reward }
        }
        other => bail!(
            "unknown command `{other}` (start, stop, estop, pause, resume, label EP success|failure, reward EP VALUE, quit)"
        ),
    };
    Ok(OperatorLine::Send(kind))
}

/// Where a command goes and what it says.
pub fn route(keys: &KeySpace, agent: Option<&str>, kind: CommandKind) -> anyhow::Result<(String, Command)> {
    let training = matches!(kind, CommandKind::PauseTraining(_));
    Ok(match agent {
        Some(id) if !training => {
            (keys.agent_command(id)?, Command { target: CommandTarget::Agent(id.to_string()), kind })
        }
        _ => (keys.command_all(), Command { target: CommandTarget::All, kind }),
    })
}

/// Reads `input` line by line and puts each command on `session` until `quit` or end of input.
pub fn run(
    session: &zenoh::Session,
    keys: &KeySpace,
    agent: Option<&str>,
    input: impl std::io::BufRead,
    mut echo: impl std::io::Write,
) -> anyhow::Result<u64> {
    use zenoh::Wait;
    let mut sent = 0u64;
    for line in input.lines() {
        let line = line.context("reading standard input")?;
        match parse_line(&line) {
            Ok(OperatorLine::Empty) => {}
            Ok(OperatorLine::Quit) => break,
            Ok(OperatorLine::Send(kind)) => {
                let (key, cmd) = route(keys, agent, kind)?;
                sent += 1;
                let env = Envelope::new(Header::new("operator", sent), Body::Command(cmd.clone()));
                // Commands go ahead of bulk traffic on a shared link (Zenoh's priority queues),
                // and unbatched.
                session
                    .put(&key, encode(&env)?)
                    .priority(zenoh::qos::Priority::RealTime)
                    .express(true)
                    .wait()
                    .map_err(|e| anyhow::anyhow!("put on {key}: {e}"))?;
                writeln!(echo, "sent {:?} to {key}", cmd.kind)?;
            }
            Err(e) => writeln!(echo, "error: {e:#}")?,
        }
    }
    Ok(sent)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_parse_to_commands_and_bad_ones_are_named() {
        assert_eq!(parse_line("s").unwrap(), OperatorLine::Send(CommandKind::Start));
        assert_eq!(parse_line("  ESTOP ").unwrap(), OperatorLine::Send(CommandKind::EStop));
        assert_eq!(parse_line("pause").unwrap(), OperatorLine::Send(CommandKind::PauseTraining(true)));
        assert_eq!(parse_line("d").unwrap(), OperatorLine::Send(CommandKind::Discard));
        assert_eq!(
            parse_line("label 12 failure").unwrap(),
            OperatorLine::Send(CommandKind::Label { episode_id: 12, success: false })
        );
        assert_eq!(
            parse_line("reward 3 -2.5").unwrap(),
            OperatorLine::Send(CommandKind::ManualReward { episode_id: 3, reward: -2.5 })
        );
        assert_eq!(parse_line("").unwrap(), OperatorLine::Empty);
        assert_eq!(parse_line("q").unwrap(), OperatorLine::Quit);
        for (bad, says) in [
            ("jump", "unknown command `jump`"),
            ("label x success", "episode `x`"),
            ("label 1 maybe", "success` or `failure"),
            ("reward 1 NaN", "finite"),
            ("reward 1", "needs a value"),
        ] {
            let e = format!("{:#}", parse_line(bad).unwrap_err());
            assert!(e.contains(says), "{bad}: {e}");
        }
    }

    #[test]
    fn training_pause_goes_to_everyone_other_commands_to_the_named_agent() {
        let keys = KeySpace::new("kgrl").unwrap();
        let (k, c) = route(&keys, Some("a1"), CommandKind::PauseTraining(true)).unwrap();
        assert_eq!((k.as_str(), &c.target), ("kgrl/command", &CommandTarget::All));
        let (k, c) = route(&keys, Some("a1"), CommandKind::EStop).unwrap();
        assert_eq!((k.as_str(), &c.target), ("kgrl/agent/a1/command", &CommandTarget::Agent("a1".into())));
        let (k, _) = route(&keys, None, CommandKind::Start).unwrap();
        assert_eq!(k, "kgrl/command");
    }
}
