//! What a damaged stretch of a segment is, and the words for it in messages.
use serde::Serialize;

use super::segment_name;

/// What a damaged stretch of a segment is, for messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DamageKind {
    /// Bytes that hold no valid chunk, with valid chunks after them.
    Unreadable,
    /// A whole chunk (its declared length fits in the file) that fails its CRC or whose records do
    /// not parse, with no valid chunk after it.
    BadChunk,
    /// Bytes at the end of a closed segment that hold no valid chunk.
    ClosedTail,
    /// The segment (offset and bytes 0) follows a break in the sequence: segments
    /// `missing_from..number` are not in the folder.
    AfterGap { missing_from: u32, number: u32 },
}

/// A damaged stretch of a segment: bytes that hold no valid chunk and are not a torn tail.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Damage {
    pub offset: u64,
    pub bytes: u64,
    pub kind: DamageKind,
}

/// One damaged stretch, in words.
fn describe_one(d: &Damage) -> String {
    let (offset, bytes) = (d.offset, d.bytes);
    match d.kind {
        DamageKind::Unreadable => format!("{bytes} bytes at offset {offset} hold no valid chunk and valid chunks follow (corruption, not a torn write)"),
        DamageKind::BadChunk => format!(
            "the chunk at offset {offset} ({bytes} bytes) is whole (its declared length fits in the file) but fails its CRC check: corruption, not a torn write (a torn write is cut short by the end of the file)"
        ),
        DamageKind::ClosedTail => format!(
            "{bytes} bytes at offset {offset}, at the end of a closed segment, hold no valid chunk (written data lost, not a torn write: nothing is written to a closed segment)"
        ),
        DamageKind::AfterGap { missing_from, number } => gap_detail(missing_from, number),
    }
}

/// Damaged stretches, in words (each with its offset), for messages.
pub fn describe_damage(damage: &[Damage]) -> String {
    damage.iter().map(describe_one).collect::<Vec<_>>().join("; ")
}

/// Why segment `number` after a break in the sequence is refused, and what to do.
pub(super) fn gap_detail(missing_from: u32, number: u32) -> String {
    let missing = if missing_from + 1 == number {
        format!("{} is", segment_name(missing_from))
    } else {
        format!("{} to {} ({} segments) are", segment_name(missing_from), segment_name(number - 1), number - missing_from)
    };
    format!(
        "it is segment {number}, but {missing} missing before it: segments are numbered 0, 1, 2, … as they are written, so either segments were lost \
         (deleted or moved: restore them from a backup) or this file does not belong to the dataset (a stray, e.g. copied in: move it out of the dataset folder)"
    )
}
