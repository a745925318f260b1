//! `robot-agent run --settings agent.toml`: a settings file whose keys are `run`'s flags in
//! snake_case (`rate_hz = 100`, `connect = ["tcp/10.0.0.2:7447"]`, `eval = true`), as the
//! learner's and vision's own `--settings`. A key becomes that flag's default, so a flag on the
//! command line still overrides it, and every value goes through the flag's own parser: a value of
//! the wrong type or out of range is refused exactly as the flag would be, with the file named.
//! A key that is no flag of `run`, a table, or a list for a flag that takes one value is refused
//! by name. `deploy/configs/agent.toml` lists every key with its default.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use anyhow::Context;

/// The `--settings FILE` of a `run` command line, if there is one (`argv[0]` is the program).
pub fn settings_path(argv: &[OsString]) -> Option<PathBuf> {
    let args: Vec<&str> = argv.iter().skip(1).filter_map(|a| a.to_str()).collect();
    if args.first() != Some(&"run") {
        return None;
    }
    args.iter().enumerate().skip(1).find_map(|(i, a)| match a.strip_prefix("--settings") {
        Some("") => args.get(i + 1).map(PathBuf::from),
        Some(v) => v.strip_prefix('=').map(PathBuf::from),
        None => None,
    })
}

/// `run` with the keys of the settings file at `path` as its flags' defaults.
pub fn with_settings(run: clap::Command, path: &Path) -> anyhow::Result<clap::Command> {
    let text = std::fs::read_to_string(path).with_context(|| format!("--settings {}", path.display()))?;
    let table: toml::Table =
        toml::from_str(&text).with_context(|| format!("--settings {}: not TOML", path.display()))?;
    let file = path.display().to_string();
    let mut run = run;
    for (key, value) in table {
        let arg = run
            .get_arguments()
            .find(|a| a.get_id().as_str() == key && a.get_long().is_some() && key != "settings")
            .with_context(|| {
                let known: Vec<String> = run
                    .get_arguments()
                    .filter(|a| a.get_long().is_some() && a.get_id().as_str() != "settings")
                    .map(|a| a.get_id().to_string())
                    .collect();
                format!(
                    "{file}: unknown key `{key}` (the keys are run's flags in snake_case: {})",
                    known.join(", ")
                )
            })?;
        let takes_a_list = matches!(arg.get_action(), clap::ArgAction::Append);
        let scalar = |v: &toml::Value| -> anyhow::Result<String> {
            match v {
                toml::Value::String(s) => Ok(s.clone()),
                toml::Value::Integer(i) => Ok(i.to_string()),
                toml::Value::Float(f) => Ok(f.to_string()),
                toml::Value::Boolean(b) => Ok(b.to_string()),
                other => anyhow::bail!(
                    "{file}: `{key}` must be a string, number or boolean, got a {}",
                    other.type_str()
                ),
            }
        };
        let values: Vec<String> = match &value {
            toml::Value::Array(items) if takes_a_list => {
                items.iter().map(scalar).collect::<anyhow::Result<_>>()?
            }
            toml::Value::Array(_) => anyhow::bail!("{file}: `{key}` takes one value, not a list"),
            v => vec![scalar(v)?],
        };
        run = run
            .mut_arg(key.as_str(), |a| a.default_values(values.into_iter().map(clap::builder::OsStr::from)));
    }
    Ok(run)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn argv(a: &[&str]) -> Vec<OsString> {
        std::iter::once("robot-agent").chain(a.iter().copied()).map(OsString::from).collect()
    }

    #[test]
    fn the_settings_flag_is_found_in_either_spelling_and_only_for_run() {
        assert_eq!(
            settings_path(&argv(&["run", "--seed", "1", "--settings", "a.toml"])),
            Some("a.toml".into())
        );
        assert_eq!(settings_path(&argv(&["run", "--settings=b.toml"])), Some("b.toml".into()));
        assert_eq!(settings_path(&argv(&["record", "--settings", "a.toml"])), None);
        assert_eq!(settings_path(&argv(&["run", "--seed", "1"])), None);
    }
}
