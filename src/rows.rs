//! The paper's padded rows: a 2D array of uneven rows stored with a fixed row capacity in one
//! allocation, a row-length array, and rows grouped into batches that are marked dirty when a row
//! changes, so that an upload moves only the batches a cut touched.
//!
//! After [`PaddedRows::new`] nothing is reallocated by a row's rewrite: rows are rewritten in
//! place, and a row that would grow past the capacity is an [`EfgError::RowOverflow`], never a
//! write out of bounds. The one reallocation is explicit: [`PaddedRows::grow_rows`] adds rows
//! (callers grow in large steps, and the next upload is a full one).

use crate::error::{EfgError, Result};

/// A fixed-capacity 2D array with uneven rows (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct PaddedRows<T> {
    data: Vec<T>,
    lens: Vec<u32>,
    capacity: usize,
    batch_rows: usize,
    dirty: Vec<bool>,
    fill: T,
}

impl<T: Copy> PaddedRows<T> {
    /// `rows` empty rows of `capacity` entries each, padded with `fill`, grouped in batches of
    /// `batch_rows` rows. Every batch starts dirty (nothing has been uploaded yet).
    pub fn new(rows: usize, capacity: usize, batch_rows: usize, fill: T) -> Result<Self> {
        if capacity == 0 || batch_rows == 0 {
            return Err(EfgError::InvalidSetting(format!(
                "padded rows need capacity > 0 and batch size > 0 (got {capacity}, {batch_rows})"
            )));
        }
        let batches = rows.div_ceil(batch_rows);
        Ok(Self {
            data: vec![fill; rows * capacity],
            lens: vec![0; rows],
            capacity,
            batch_rows,
            dirty: vec![true; batches],
            fill,
        })
    }

    /// Number of rows.
    #[inline]
    pub fn rows(&self) -> usize {
        self.lens.len()
    }

    /// Entries a row can hold.
    #[inline]
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Current length of row `i`.
    #[inline]
    pub fn len(&self, i: usize) -> usize {
        self.lens[i] as usize
    }

    /// Whether there are no rows.
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.lens.is_empty()
    }

    /// The used part of row `i`.
    #[inline]
    pub fn row(&self, i: usize) -> &[T] {
        let start = i * self.capacity;
        &self.data[start..start + self.lens[i] as usize]
    }

    /// Mutable used part of row `i` (marks its batch dirty).
    #[inline]
    pub fn row_mut(&mut self, i: usize) -> &mut [T] {
        self.mark_dirty(i);
        let start = i * self.capacity;
        let len = self.lens[i] as usize;
        &mut self.data[start..start + len]
    }

    /// The whole padded storage, `rows * capacity` entries: what a full upload moves.
    #[inline]
    pub fn data(&self) -> &[T] {
        &self.data
    }

    /// The row-length array.
    #[inline]
    pub fn lens(&self) -> &[u32] {
        &self.lens
    }

    /// The entry at flat index `row * capacity + slot` (valid or padding).
    #[inline]
    pub fn flat(&self, index: usize) -> T {
        self.data[index]
    }

    /// Replaces row `i` with `values`; pads the rest. Fails, changing nothing, if `values` does
    /// not fit.
    pub fn set_row(&mut self, i: usize, values: &[T]) -> Result<()> {
        if values.len() > self.capacity {
            return Err(EfgError::RowOverflow { row: i, needed: values.len(), capacity: self.capacity });
        }
        let start = i * self.capacity;
        self.data[start..start + values.len()].copy_from_slice(values);
        for v in &mut self.data[start + values.len()..start + self.capacity] {
            *v = self.fill;
        }
        self.lens[i] = values.len() as u32;
        self.mark_dirty(i);
        Ok(())
    }

    /// Grows the array to `rows` rows (no-op if it has that many): every row keeps its values, the
    /// new ones are empty, and every batch is marked dirty, since a device copy must be
    /// reallocated and uploaded whole. The one reallocation padded rows make; callers grow in
    /// large, amortised steps.
    pub fn grow_rows(&mut self, rows: usize) {
        if rows <= self.rows() {
            return;
        }
        self.data.resize(rows * self.capacity, self.fill);
        self.lens.resize(rows, 0);
        self.dirty = vec![true; rows.div_ceil(self.batch_rows)];
    }

    /// Appends `value` to row `i`. Fails, changing nothing, if the row is full.
    pub fn push(&mut self, i: usize, value: T) -> Result<()> {
        let len = self.lens[i] as usize;
        if len >= self.capacity {
            return Err(EfgError::RowOverflow { row: i, needed: len + 1, capacity: self.capacity });
        }
        self.data[i * self.capacity + len] = value;
        self.lens[i] += 1;
        self.mark_dirty(i);
        Ok(())
    }

    /// Removes entry `slot` of row `i` by moving the last entry into its place (order is not
    /// kept; callers that need order use [`PaddedRows::set_row`]).
    pub fn swap_remove(&mut self, i: usize, slot: usize) -> T {
        let len = self.lens[i] as usize;
        assert!(slot < len, "slot {slot} out of row {i} of length {len}");
        let start = i * self.capacity;
        let v = self.data[start + slot];
        self.data[start + slot] = self.data[start + len - 1];
        self.data[start + len - 1] = self.fill;
        self.lens[i] -= 1;
        self.mark_dirty(i);
        v
    }

    /// Marks the batch holding row `i` dirty.
    #[inline]
    pub fn mark_dirty(&mut self, i: usize) {
        self.dirty[i / self.batch_rows] = true;
    }

    /// Marks every batch dirty (a fresh device copy needs them all).
    pub fn mark_all_dirty(&mut self) {
        self.dirty.iter_mut().for_each(|d| *d = true);
    }

    /// Rows per batch.
    #[inline]
    pub fn batch_rows(&self) -> usize {
        self.batch_rows
    }

    /// Number of batches.
    #[inline]
    pub fn batch_count(&self) -> usize {
        self.dirty.len()
    }

    /// Number of dirty batches.
    pub fn dirty_batch_count(&self) -> usize {
        self.dirty.iter().filter(|d| **d).count()
    }

    /// The dirty rows as coalesced half-open row ranges `[start, end)`: adjacent dirty batches
    /// merge into one range, so one range is one write.
    pub fn dirty_row_ranges(&self) -> Vec<(usize, usize)> {
        let mut out: Vec<(usize, usize)> = Vec::new();
        for (b, _) in self.dirty.iter().enumerate().filter(|(_, d)| **d) {
            let start = b * self.batch_rows;
            let end = ((b + 1) * self.batch_rows).min(self.rows());
            match out.last_mut() {
                Some(last) if last.1 == start => last.1 = end,
                _ => out.push((start, end)),
            }
        }
        out
    }

    /// Bytes a full upload moves: the padded data plus the length array.
    pub fn full_upload_bytes(&self) -> usize {
        self.data.len() * std::mem::size_of::<T>() + self.lens.len() * std::mem::size_of::<u32>()
    }

    /// Bytes a batched upload of the dirty batches moves (their data and their lengths).
    pub fn dirty_upload_bytes(&self) -> usize {
        let row_bytes = self.capacity * std::mem::size_of::<T>() + std::mem::size_of::<u32>();
        self.dirty_row_ranges().iter().map(|(s, e)| (e - s) * row_bytes).sum()
    }

    /// Bytes of the padded data alone (no lengths), for arrays that share another's lengths.
    pub fn full_data_bytes(&self) -> usize {
        self.data.len() * std::mem::size_of::<T>()
    }

    /// Bytes of the dirty batches' data alone (no lengths).
    pub fn dirty_data_bytes(&self) -> usize {
        let row_bytes = self.capacity * std::mem::size_of::<T>();
        self.dirty_row_ranges().iter().map(|(s, e)| (e - s) * row_bytes).sum()
    }

    /// Number of rows in dirty batches.
    pub fn dirty_rows(&self) -> usize {
        self.dirty_row_ranges().iter().map(|(s, e)| e - s).sum()
    }

    /// Clears every dirty mark (after an upload).
    pub fn clear_dirty(&mut self) {
        self.dirty.iter_mut().for_each(|d| *d = false);
    }

    /// Bytes held by this structure (data, lengths, dirty marks).
    pub fn memory_bytes(&self) -> usize {
        self.data.capacity() * std::mem::size_of::<T>() + self.lens.capacity() * 4 + self.dirty.capacity()
    }

    /// Address of the data block: it never changes after construction (tests check this).
    pub fn data_ptr(&self) -> *const T {
        self.data.as_ptr()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A row that would overflow is refused and left untouched; nothing is reallocated.
    #[test]
    fn overflow_is_an_error_and_storage_never_moves() {
        let mut r = PaddedRows::new(10, 3, 4, u32::MAX).unwrap();
        let ptr = r.data_ptr();
        r.set_row(2, &[1, 2, 3]).unwrap();
        assert_eq!(r.push(2, 4), Err(EfgError::RowOverflow { row: 2, needed: 4, capacity: 3 }));
        assert_eq!(r.row(2), &[1, 2, 3]);
        assert!(r.set_row(3, &[1, 2, 3, 4]).is_err());
        assert_eq!(r.len(3), 0);
        assert_eq!(r.swap_remove(2, 0), 1);
        assert_eq!(r.row(2), &[3, 2]);
        assert_eq!(r.data()[8], u32::MAX, "removed slot is padding again");
        assert_eq!(r.data_ptr(), ptr);
    }

    /// Dirty batches coalesce into ranges and the byte count is exactly those rows.
    #[test]
    fn dirty_ranges_and_bytes() {
        let mut r = PaddedRows::new(10, 2, 3, 0u32).unwrap();
        assert_eq!(r.batch_count(), 4);
        assert_eq!(r.full_upload_bytes(), 10 * 2 * 4 + 10 * 4);
        r.clear_dirty();
        assert_eq!(r.dirty_upload_bytes(), 0);
        r.push(0, 7).unwrap();
        r.push(4, 7).unwrap();
        r.push(9, 7).unwrap();
        assert_eq!(r.dirty_row_ranges(), vec![(0, 6), (9, 10)]);
        assert_eq!(r.dirty_upload_bytes(), 7 * (2 * 4 + 4));
    }
}
