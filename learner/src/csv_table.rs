//! A run's CSV file (`metrics.csv`, `builds.csv`) read by column name.
//!
//! The trainer writes these files and a newer build may add columns, so
//! every reader looks a column up by its header name rather than by
//! position. A row torn by a kill mid-write is shorter than the header, or
//! has a cell that does not parse: readers skip such rows, as the trainer
//! does when it resumes.

use std::path::Path;

/// The text of a CSV file with its header split into column names.
#[derive(Clone, Debug)]
pub struct CsvTable {
    header: Vec<String>,
    body: String,
}

impl CsvTable {
    /// Reads `path`; an empty file is a table without columns or rows.
    pub fn read(path: &Path) -> std::io::Result<Self> {
        Ok(Self::parse(&std::fs::read_to_string(path)?))
    }

    /// Splits `text` into its header and its body.
    pub fn parse(text: &str) -> Self {
        let (head, body) = text.split_once('\n').unwrap_or((text, ""));
        CsvTable {
            header: head.trim_end().split(',').map(str::to_owned).collect(),
            body: body.to_owned(),
        }
    }

    /// The index of the column named `name`.
    pub fn column(&self, name: &str) -> Option<usize> {
        self.header.iter().position(|h| h == name)
    }

    /// The non-blank data rows, in file order, each split into its cells.
    pub fn rows(&self) -> impl DoubleEndedIterator<Item = Vec<&str>> + '_ {
        self.body
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(|l| l.split(',').collect())
    }

    /// `(a, b)` per row where both cells parse; other rows are skipped.
    pub fn pairs<A: std::str::FromStr, B: std::str::FromStr>(
        &self,
        a: usize,
        b: usize,
    ) -> Vec<(A, B)> {
        self.rows()
            .filter_map(|cells| {
                let x = cells.get(a)?.parse().ok()?;
                let y = cells.get(b)?.parse().ok()?;
                Some((x, y))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_are_found_by_name_and_torn_rows_skipped() {
        let t = CsvTable::parse("frames,updates,wall_s\n10,1,2.5\n\n20,2,4.0\n30,3\n40,x,9\n");
        assert_eq!(t.column("updates"), Some(1));
        assert_eq!(t.column("wall_s"), Some(2));
        assert_eq!(t.column("fps"), None);
        assert_eq!(t.rows().count(), 4);
        assert_eq!(t.rows().nth(2), Some(vec!["30", "3"]));
        let pairs: Vec<(u64, f64)> = t.pairs(1, 2);
        assert_eq!(pairs, vec![(1, 2.5), (2, 4.0)]);
    }

    #[test]
    fn a_file_with_only_a_header_or_nothing_has_no_rows() {
        let t = CsvTable::parse("a,b\n");
        assert_eq!(t.column("b"), Some(1));
        assert_eq!(t.rows().count(), 0);
        let t = CsvTable::parse("");
        assert_eq!(t.column("a"), None);
        assert_eq!(t.rows().count(), 0);
        let t = CsvTable::parse("a,b\r\n1,2\r\n");
        assert_eq!(t.column("b"), Some(1));
        assert_eq!(t.pairs::<u32, u32>(0, 1), vec![(1, 2)]);
    }
}
