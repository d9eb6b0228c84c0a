//! Where a stored record lies: the types the store writes and its per-segment index persists
//! (a module of their own, so neither of the two imports the other).

/// Where a stored frame (FrameHeader + payload) lies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameLoc {
    pub segment: u32,
    pub offset: u64,
    pub len: u32,
}

/// A record that a chunk write made durable, with its location.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WrittenRecord {
    pub source: u16,
    pub slot: u32,
    pub seq: u64,
    pub loc: FrameLoc,
    /// Whether the step ends an episode, for the dataset's episode count.
    pub is_last: bool,
}
