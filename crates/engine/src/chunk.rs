//! A loaded chunk: a [`Points`] set (core plus halo) and the store slot of each point.
//! The arithmetic sees only the points; the engine maps results back by slot.

use crate::Slot;
use pointsieve_core::ids::PointId;
use pointsieve_core::points::{Points, Region};

/// The points of one unit of work and where each lives in the store.
#[derive(Debug, Clone, Default)]
pub struct Chunk {
    /// Positions, ids, core flags and the certified region.
    pub points: Points,
    /// Store slot of each point ([`Slot::NONE`] for points that are not in the store).
    pub slot: Vec<Slot>,
}

impl std::ops::Deref for Chunk {
    type Target = Points;
    fn deref(&self) -> &Points {
        &self.points
    }
}

impl std::ops::DerefMut for Chunk {
    fn deref_mut(&mut self) -> &mut Points {
        &mut self.points
    }
}

impl Chunk {
    /// An empty chunk covering `region`.
    pub fn with_region(region: Region) -> Chunk {
        Chunk {
            points: Points::with_region(region),
            slot: Vec::new(),
        }
    }

    /// Appends one point.
    #[inline]
    pub fn push(&mut self, p: [f64; 3], id: PointId, slot: Slot, core: bool) {
        self.points.push(p, id, core);
        self.slot.push(slot);
    }

    /// Bytes held by the arrays (for the memory budget).
    pub fn heap_bytes(&self) -> usize {
        self.points.heap_bytes() + self.slot.capacity() * 4
    }
}
