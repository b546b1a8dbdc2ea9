//! One error type for everything that reads or writes project files. Every
//! variant names the file, and the column or key when there is one, so that a
//! batch can report the fault in one line and go on.

use std::path::PathBuf;

/// A word that is not one of a fixed set of names: a flag's or a file's
/// choice (`FromStr` of the library's named enums).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} `{given}` (known: {})", known.join(", "))]
pub struct UnknownName {
    pub what: &'static str,
    pub given: String,
    pub known: &'static [&'static str],
}

/// `given` as the named enum `T`, read by its serde names (which `known`,
/// the enum's `NAMES`, lists for the message): the names have one
/// definition, the enum's serde attributes.
pub fn parse_name<T: serde::de::DeserializeOwned>(
    what: &'static str,
    given: &str,
    known: &'static [&'static str],
) -> Result<T, UnknownName> {
    use serde::de::IntoDeserializer;
    let de: serde::de::value::StrDeserializer<'_, serde::de::value::Error> = given.into_deserializer();
    T::deserialize(de).map_err(|_| UnknownName {
        what,
        given: given.to_string(),
        known,
    })
}

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a readable Parquet file ({msg})")]
    Parquet { path: PathBuf, msg: String },
    #[error("{path}: not readable CSV ({msg})")]
    Csv { path: PathBuf, msg: String },
    #[error("{path}: the file holds no rows")]
    Empty { path: PathBuf },
    #[error("{path}: missing column `{column}`")]
    MissingColumn { path: PathBuf, column: String },
    #[error("{path}: column `{column}` has type {found}, expected {expected}")]
    BadType {
        path: PathBuf,
        column: String,
        found: String,
        expected: &'static str,
    },
    #[error("{path}: column `{column}` row {row}: {what}")]
    BadValue {
        path: PathBuf,
        column: String,
        row: usize,
        what: String,
    },
    #[error("{path}: metadata `{key}`: {what}")]
    BadMeta { path: PathBuf, key: String, what: String },
    #[error(transparent)]
    Output(#[from] super::outputs::OutputError),
}

impl DataError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn parquet(path: impl Into<PathBuf>, e: impl std::fmt::Display) -> Self {
        DataError::Parquet {
            path: path.into(),
            msg: e.to_string(),
        }
    }

    pub(crate) fn meta(path: impl Into<PathBuf>, key: &str, what: impl Into<String>) -> Self {
        DataError::BadMeta {
            path: path.into(),
            key: key.to_string(),
            what: what.into(),
        }
    }
}
