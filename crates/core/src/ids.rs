//! What an integer means. Three index spaces meet in the engine: the global point id
//! (file number, record number, flattened), the store slot (a participating point's
//! place in cell order) and a point's index inside one loaded chunk. Ids and slots get
//! their own types so that an array indexed by one cannot be read with the other; the
//! point state byte has one decoder.

/// A point's global id: its record number counted over all inputs in order. Ties in
/// k-NN distance are broken by the smaller id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
#[repr(transparent)]
pub struct PointId(pub u64);

impl PointId {
    /// The id as an array index.
    #[inline]
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// What happened to a point, one byte per global id: alive, ignored (takes no part), or
/// removed in pass p (1..=254).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(transparent)]
pub struct PointState(u8);

/// The decoded [`PointState`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fate {
    /// Takes part and was not removed.
    Alive,
    /// Takes no part (an ignored class, or withheld): neither judged nor a neighbour.
    Ignored,
    /// Removed in this pass (1-based).
    Removed(u8),
}

impl PointState {
    /// Alive: takes part, not removed.
    pub const ALIVE: PointState = PointState(0);
    /// Takes no part.
    pub const IGNORED: PointState = PointState(255);
    /// The largest pass number a state can record.
    pub const MAX_PASS: u8 = 254;

    /// The state as its byte (for files that carry states: every byte is a state).
    #[inline]
    pub fn byte(self) -> u8 {
        self.0
    }

    /// The state a byte stands for (the inverse of [`PointState::byte`]).
    #[inline]
    pub fn from_byte(b: u8) -> PointState {
        PointState(b)
    }

    /// Removed in `pass` (1..=254).
    #[inline]
    pub fn removed_in(pass: u8) -> PointState {
        debug_assert!((1..=Self::MAX_PASS).contains(&pass));
        PointState(pass)
    }

    /// The one decoder of the state byte.
    #[inline]
    pub fn fate(self) -> Fate {
        match self.0 {
            0 => Fate::Alive,
            255 => Fate::Ignored,
            p => Fate::Removed(p),
        }
    }

    /// True for an alive point.
    #[inline]
    pub fn is_alive(self) -> bool {
        self == Self::ALIVE
    }

    /// True for a point that takes part (alive or removed by some pass).
    #[inline]
    pub fn takes_part(self) -> bool {
        self != Self::IGNORED
    }

    /// The pass that removed the point, if any.
    #[inline]
    pub fn removed_pass(self) -> Option<u8> {
        match self.fate() {
            Fate::Removed(p) => Some(p),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_state_byte_decodes_one_way() {
        assert_eq!(PointState::ALIVE.fate(), Fate::Alive);
        assert_eq!(PointState::IGNORED.fate(), Fate::Ignored);
        assert_eq!(PointState::removed_in(3).fate(), Fate::Removed(3));
        assert_eq!(PointState::removed_in(3).removed_pass(), Some(3));
        assert!(PointState::removed_in(1).takes_part());
        assert!(!PointState::IGNORED.takes_part());
        assert_eq!(PointState::default(), PointState::ALIVE);
    }
}
