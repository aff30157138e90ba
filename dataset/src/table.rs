//! CSV tables with a fixed header (`frames.csv`, `gt/objects.csv`): one reader, by the csv
//! crate, that checks the header and names the line and column of a bad row.
//!
//! Owns: reading a table into rows. Never: knows any table's meaning.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

/// A table that cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum TableError {
    /// Opening or reading failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The table.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The first line is not the table's header.
    #[error("{}: line 1: the header must be `{expected}`", path.display())]
    Header {
        /// The table.
        path: PathBuf,
        /// The header the format requires.
        expected: &'static str,
    },
    /// A row does not parse.
    #[error("{}: line {line}: {column}: {source}", path.display())]
    Row {
        /// The table.
        path: PathBuf,
        /// 1-based line.
        line: u64,
        /// The column at fault (`row` when the row as a whole is wrong).
        column: &'static str,
        /// What the CSV reader said.
        source: csv::Error,
    },
}

/// Reads the rows of the table at `path`, whose first line must be `header` (blank lines
/// skipped, fields trimmed).
pub fn read_rows<T: DeserializeOwned>(
    path: &Path,
    header: &'static str,
) -> Result<Vec<T>, TableError> {
    let file = std::fs::File::open(path).map_err(|source| TableError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_reader(std::io::BufReader::new(file));
    let header_ok = reader
        .headers()
        .map(|h| h.iter().collect::<Vec<_>>().join(",") == header)
        .unwrap_or(false);
    if !header_ok {
        return Err(TableError::Header {
            path: path.to_path_buf(),
            expected: header,
        });
    }
    reader
        .deserialize()
        .map(|row| {
            row.map_err(|source| {
                let column = match source.kind() {
                    csv::ErrorKind::Deserialize { err, .. } => {
                        err.field().and_then(|i| header.split(',').nth(i as usize))
                    }
                    _ => None,
                };
                TableError::Row {
                    path: path.to_path_buf(),
                    line: source.position().map_or(0, |p| p.line()),
                    column: column.unwrap_or("row"),
                    source,
                }
            })
        })
        .collect()
}
