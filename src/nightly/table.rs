//! Small Parquet tables with text and f64 columns (segments, defects): the
//! f64 column type of `data::table::write_table` has no text, and a `line`
//! column keeps the files readable as one table by DuckDB or pyarrow.
//! Written atomically; NaN is written as null and read back as NaN.
//!
//! Layer: workflows (nightly). May import the data layer's Parquet writer; nothing above.

use crate::data::table::write_arrays;
use crate::data::DataError;
use arrow::array::{Array, ArrayRef, Float64Array, StringArray};
use arrow::datatypes::{DataType, Field};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// One column of a table.
#[derive(Debug, Clone, PartialEq)]
pub enum Col {
    Text(Vec<String>),
    Num(Vec<f64>),
}

impl Col {
    fn len(&self) -> usize {
        match self {
            Col::Text(v) => v.len(),
            Col::Num(v) => v.len(),
        }
    }
}

/// Writes named columns in the given order, with file metadata.
pub fn write_mixed(path: &Path, columns: &[(&str, Col)], meta: &BTreeMap<String, String>) -> Result<(), DataError> {
    let rows = columns.first().map_or(0, |c| c.1.len());
    if let Some((name, c)) = columns.iter().find(|c| c.1.len() != rows) {
        return Err(DataError::BadValue {
            path: path.to_path_buf(),
            column: name.to_string(),
            row: c.len(),
            what: format!("has {} rows, the first column {rows}", c.len()),
        });
    }
    let fields: Vec<Field> = columns
        .iter()
        .map(|(n, c)| match c {
            Col::Text(_) => Field::new(*n, DataType::Utf8, false),
            Col::Num(_) => Field::new(*n, DataType::Float64, true),
        })
        .collect();
    let arrays: Vec<ArrayRef> = columns
        .iter()
        .map(|(_, c)| match c {
            Col::Text(v) => Arc::new(StringArray::from(v.clone())) as ArrayRef,
            Col::Num(v) => {
                Arc::new(v.iter().map(|x| x.is_finite().then_some(*x)).collect::<Float64Array>()) as ArrayRef
            }
        })
        .collect();
    write_arrays(path, fields, arrays, meta)
}

/// Reads every text and f64 column of a table (other types are skipped).
pub fn read_mixed(path: &Path) -> Result<BTreeMap<String, Col>, DataError> {
    let perr = |msg: String| DataError::Parquet {
        path: path.to_path_buf(),
        msg,
    };
    let file = std::fs::File::open(path).map_err(|e| DataError::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| perr(e.to_string()))?;
    // the columns come from the schema, so a table of no rows (a night
    // without defects) still has them
    let mut out: BTreeMap<String, Col> = BTreeMap::new();
    for f in builder.schema().fields() {
        match f.data_type() {
            DataType::Utf8 => out.insert(f.name().clone(), Col::Text(Vec::new())),
            DataType::Float64 => out.insert(f.name().clone(), Col::Num(Vec::new())),
            _ => None,
        };
    }
    let reader = builder.build().map_err(|e| perr(e.to_string()))?;
    for batch in reader {
        let batch = batch.map_err(|e| perr(e.to_string()))?;
        for (f, a) in batch.schema().fields().iter().zip(batch.columns()) {
            if let Some(s) = a.as_any().downcast_ref::<StringArray>() {
                let e = out.entry(f.name().clone()).or_insert_with(|| Col::Text(Vec::new()));
                if let Col::Text(v) = e {
                    v.extend((0..s.len()).map(|i| s.value(i).to_string()));
                }
            } else if let Some(x) = a.as_any().downcast_ref::<Float64Array>() {
                let e = out.entry(f.name().clone()).or_insert_with(|| Col::Num(Vec::new()));
                if let Col::Num(v) = e {
                    v.extend((0..x.len()).map(|i| if x.is_null(i) { f64::NAN } else { x.value(i) }));
                }
            }
        }
    }
    Ok(out)
}

/// A text column of a read table, or an error naming it.
pub fn text<'a>(t: &'a BTreeMap<String, Col>, path: &Path, name: &str) -> Result<&'a [String], DataError> {
    match t.get(name) {
        Some(Col::Text(v)) => Ok(v),
        _ => Err(DataError::MissingColumn {
            path: path.to_path_buf(),
            column: name.to_string(),
        }),
    }
}

/// An f64 column of a read table, or an error naming it.
pub fn num<'a>(t: &'a BTreeMap<String, Col>, path: &Path, name: &str) -> Result<&'a [f64], DataError> {
    match t.get(name) {
        Some(Col::Num(v)) => Ok(v),
        _ => Err(DataError::MissingColumn {
            path: path.to_path_buf(),
            column: name.to_string(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_with_nulls() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.parquet");
        let cols = [
            ("line", Col::Text(vec!["a".into(), "b".into()])),
            ("v", Col::Num(vec![1.5, f64::NAN])),
        ];
        write_mixed(&p, &cols, &BTreeMap::new()).unwrap();
        let t = read_mixed(&p).unwrap();
        assert_eq!(text(&t, &p, "line").unwrap(), ["a", "b"]);
        let v = num(&t, &p, "v").unwrap();
        assert_eq!(v[0], 1.5);
        assert!(v[1].is_nan());
        assert!(num(&t, &p, "w").is_err());
    }

    /// A table of no rows reads back with its columns, empty: a night
    /// without defects is still an earlier night for the next one's trend.
    #[test]
    fn empty_tables_keep_their_columns() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.parquet");
        let cols = [("line", Col::Text(Vec::new())), ("v", Col::Num(Vec::new()))];
        write_mixed(&p, &cols, &BTreeMap::new()).unwrap();
        let t = read_mixed(&p).unwrap();
        assert!(text(&t, &p, "line").unwrap().is_empty());
        assert!(num(&t, &p, "v").unwrap().is_empty());
        assert!(num(&t, &p, "w").is_err());
    }
}
