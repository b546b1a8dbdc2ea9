//! The command line's side of fleetgeom: one module per command (its
//! arguments and its printing) over the library, and what every command
//! shares: the device flag, range checks, the one-line error and the
//! exit-code rules. Layer: cli, the top; it may import any library module,
//! and nothing in the library imports it.

pub mod accuracy;
pub mod alloc;
pub mod bank;
pub mod bench;
#[cfg(feature = "cluster")]
pub mod bench_cluster;
#[cfg(feature = "cluster")]
pub mod cluster;
pub mod demo;
pub mod estimate;
pub mod fit;
pub mod ingest;
pub mod nightly;
pub mod peers;
pub mod progress;
pub mod setup;
pub mod simulate;
#[cfg(feature = "cluster")]
pub mod sql;
pub mod track;
pub mod uncertainty;
pub mod validate;
pub mod vehicle;

use anyhow::{bail, Result};
use clap::Args;
use fleetgeom::compute::{self, Backend, DeviceRequest};

/// What every command gets from the global flags.
pub struct Globals {
    /// Hide progress bars.
    pub quiet: bool,
    /// The memory a job may use, bytes (from `--max-memory` or the default share).
    pub memory_limit: u64,
    /// `-v` given once or more: commands say more (e.g. the nightly job's time per stage).
    pub verbose: bool,
}

/// A usage error found after parsing (a flag's value out of range, flags
/// that do not fit together): exit code 2, like clap's own.
#[derive(Debug)]
pub struct Usage(pub String);

impl std::fmt::Display for Usage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Usage {}

/// Returns a usage error (exit 2) from the enclosing function.
macro_rules! usage {
    ($($arg:tt)*) => {
        return Err(anyhow::Error::new($crate::cli::Usage(format!($($arg)*))))
    };
}
pub(crate) use usage;

/// Whether an error is the user's usage (exit 2) rather than bad input (exit 1).
pub fn is_usage(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<Usage>().is_some()
            || c.downcast_ref::<fleetgeom::ident::IdentError>()
                .is_some_and(fleetgeom::ident::IdentError::is_usage)
    })
}

/// An error and its causes as one line: a cause already spelled out by the
/// message before it is left out (no "X: X"), and multi-line messages
/// (TOML's, with a source excerpt) keep their first and last lines.
pub fn error_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = one_line(&cause.to_string());
        if text.is_empty() || line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}

/// A message on one line: a multi-line message (a parser's, with an excerpt
/// of the source and a caret) keeps its first and last non-empty lines.
pub fn one_line(msg: &str) -> String {
    let lines: Vec<&str> = msg.lines().map(str::trim).filter(|l| !l.is_empty()).collect();
    match lines.as_slice() {
        [] => String::new(),
        [one] => one.to_string(),
        [first, .., last] => format!("{first}: {last}"),
    }
}

/// Checks a numeric flag against its documented range (inclusive), before
/// any work: a NaN or an out-of-range value is a usage error naming the flag.
pub fn check_range(flag: &str, value: f64, lo: f64, hi: f64, unit: &str) -> Result<()> {
    if !(value >= lo && value <= hi) {
        usage!("{flag} {value}: must be between {lo} and {hi}{unit}");
    }
    Ok(())
}

/// A flag whose values are a library enum's names: `--help` lists them, and
/// the enum's `FromStr` turns the chosen one into the value (the library
/// itself knows nothing of clap).
pub fn choice<T>(names: &'static [&'static str]) -> impl clap::builder::TypedValueParser<Value = T>
where
    T: std::str::FromStr + Clone + Send + Sync + 'static,
    T::Err: std::fmt::Display,
{
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(names).try_map(|s| s.parse::<T>().map_err(|e| e.to_string()))
}

/// Where compute runs.
#[derive(Args, Clone)]
pub struct DeviceArg {
    /// auto: a real GPU when present, else the CPU; cpu; gpu (any adapter, the software one included).
    #[arg(long, default_value = "auto", value_parser = choice::<DeviceRequest>(&DeviceRequest::NAMES))]
    pub device: DeviceRequest,
}

impl DeviceArg {
    /// Opens the chosen backend and says which it is: on stderr when the
    /// user asked for the GPU (so they see which adapter ran), else with -v.
    pub fn open(&self) -> Result<Box<dyn Backend>> {
        let b = compute::open(self.device)?;
        if self.device == DeviceRequest::Gpu {
            eprintln!("compute: {}", b.describe());
        } else {
            tracing::info!("compute: {}", b.describe());
        }
        Ok(b)
    }
}

/// `skipped FILE: reason`, with the file named once even when the reason
/// already starts with it.
pub fn skipped_line(f: &fleetgeom::batch::Failure) -> String {
    let path = f.path.display().to_string();
    let reason = one_line(&f.reason);
    let reason = reason.strip_prefix(&format!("{path}: ")).unwrap_or(&reason);
    format!("skipped {path}: {reason}")
}

/// Prints each failed file on stderr; fails when nothing was usable.
pub fn report_failures(failures: &[fleetgeom::batch::Failure], ok: usize) -> Result<()> {
    for f in failures {
        eprintln!("{}", skipped_line(f));
    }
    if ok == 0 {
        bail!("no usable input: every file failed");
    }
    Ok(())
}

/// Parses `A..B` (flag `flag`) into two values; a malformed range is a
/// usage error.
pub fn parse_pair<T: std::str::FromStr>(flag: &str, s: &str, what: &str, example: &str) -> Result<(T, T)> {
    let Some((a, b)) = s.split_once("..") else {
        usage!("{flag} `{s}`: expected A..B, e.g. {example}");
    };
    let p = |v: &str| -> Result<T> {
        match v.trim().parse::<T>() {
            Ok(x) => Ok(x),
            Err(_) => usage!("{flag} `{s}`: `{}` is not {what}", v.trim()),
        }
    };
    Ok((p(a)?, p(b)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every name `--device` offers parses, each to its own variant, and a
    /// wrong one is refused with the list.
    #[test]
    fn device_names_parse() {
        let parsed: Vec<DeviceRequest> = DeviceRequest::NAMES.iter().map(|n| n.parse().unwrap()).collect();
        assert_eq!(parsed, [DeviceRequest::Auto, DeviceRequest::Cpu, DeviceRequest::Gpu]);
        let e = "tpu".parse::<DeviceRequest>().unwrap_err().to_string();
        assert_eq!(e, "unknown device `tpu` (known: auto, cpu, gpu)");
    }
}
