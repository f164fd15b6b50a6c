//! The last few sub-maps' point descriptors, gathered and packed for the product: queries from
//! one place (an AR client's frames, a crowd at one square) retrieve the same references, and
//! packing 8000 points alone costs 1.6–2.0 ms of every query. Keyed by the exact point
//! list and the product, so a hit is the same input the matcher would have built.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

use crate::matching::{MatchError, PointDescriptors, Product};

/// A sub-map's descriptors as the matcher reads them: the raw rows (for refinement) and their
/// packed, normalised form (for the dual-softmax).
pub struct PackedSubmap {
    pub rows: Vec<f32>,
    pub packed: PointDescriptors,
}

struct Entry {
    points: Vec<u32>,
    product: Product,
    submap: Arc<PackedSubmap>,
}

impl Entry {
    fn is(&self, points: &[u32], product: Product) -> bool {
        self.product == product && self.points == points
    }
}

/// Most recently used first; at most `capacity` entries.
#[derive(Default)]
pub struct SubmapCache {
    entries: Mutex<VecDeque<Entry>>,
}

impl SubmapCache {
    /// The packed sub-map of `points`, from the cache or built (and kept) now from the rows that
    /// `gather` writes; `capacity` 0 builds it every time. The lock is not held while building.
    pub fn get(&self, points: &[u32], product: Product, capacity: usize, gather: impl FnOnce(&mut Vec<f32>)) -> Result<Arc<PackedSubmap>, MatchError> {
        if capacity > 0 {
            let mut e = self.entries.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(i) = e.iter().position(|x| x.is(points, product)) {
                let hit = e.remove(i).expect("found above");
                let submap = hit.submap.clone();
                e.push_front(hit);
                return Ok(submap);
            }
        }
        let mut rows = Vec::new();
        gather(&mut rows);
        let packed = PointDescriptors::for_product(&rows, product)?;
        let submap = Arc::new(PackedSubmap { rows, packed });
        if capacity > 0 {
            let mut e = self.entries.lock().unwrap_or_else(|p| p.into_inner());
            if !e.iter().any(|x| x.is(points, product)) {
                e.push_front(Entry { points: points.to_vec(), product, submap: submap.clone() });
                e.truncate(capacity);
            }
        }
        Ok(submap)
    }

    pub fn len(&self) -> usize {
        self.entries.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matching::DESCRIPTOR_DIM;

    /// Point i's descriptor: a unit vector along axis i mod 64.
    fn gather(points: &[u32]) -> impl FnOnce(&mut Vec<f32>) + '_ {
        move |rows: &mut Vec<f32>| {
            for &p in points {
                rows.extend((0..DESCRIPTOR_DIM).map(|k| if k == p as usize % DESCRIPTOR_DIM { 1.0 } else { 0.0 }));
            }
        }
    }

    #[test]
    fn the_same_points_hit_and_others_miss_most_recent_first() {
        let c = SubmapCache::default();
        let (a, b, d) = (vec![1u32, 2, 3], vec![1u32, 2, 4], vec![7u32]);
        let pa = c.get(&a, Product::Int8, 2, gather(&a)).unwrap();
        assert_eq!(pa.rows.len(), 3 * DESCRIPTOR_DIM);
        assert_eq!(pa.packed.len(), 3);
        let again = c.get(&a, Product::Int8, 2, |_| panic!("a hit gathers nothing")).unwrap();
        assert!(Arc::ptr_eq(&pa, &again));
        // Another product or another point list is another entry.
        let f32 = c.get(&a, Product::F32, 2, gather(&a)).unwrap();
        assert!(!Arc::ptr_eq(&pa, &f32));
        let pb = c.get(&b, Product::Int8, 2, gather(&b)).unwrap();
        assert_eq!(pb.rows[2 * DESCRIPTOR_DIM + 4], 1.0, "point 4's own row");
        assert_eq!(c.len(), 2, "capacity 2 holds the two most recent");
        // (a, int8) was the least recent: evicted, so it is built again.
        let rebuilt = c.get(&a, Product::Int8, 2, gather(&a)).unwrap();
        assert!(!Arc::ptr_eq(&pa, &rebuilt));
        assert_eq!(rebuilt.rows, pa.rows);
        // Capacity 0 keeps nothing and always builds.
        let c0 = SubmapCache::default();
        c0.get(&d, Product::Int8, 0, gather(&d)).unwrap();
        assert!(c0.is_empty());
    }
}
