//! The store's tests: writing, reopening, scanning and damage, through the files on disk.
use super::*;
use proto::config::FsyncPolicy;
use proto::wire::{FrameHeader, PayloadKind};
use std::fs::OpenOptions;

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tandem-store-{name}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&d);
    d
}

fn header(seq: u64, len: usize) -> FrameHeader {
    let mut h = FrameHeader::new(PayloadKind::Step, len as u32);
    h.seq = seq;
    h
}

fn read_all(dir: &Path) -> Vec<(u16, u64, Vec<u8>)> {
    let mut out = Vec::new();
    for s in segments(dir).unwrap() {
        scan_segment(&s, |r| out.push((r.source, r.header.seq, r.payload.to_vec()))).unwrap();
    }
    out
}

#[test]
fn records_come_back_in_order_after_reopening() {
    let dir = tmpdir("order");
    let (mut w, _) = DatasetWriter::open(&dir, 3, FsyncPolicy::Chunk).unwrap();
    for i in 0..7u64 {
        if w.append((i % 2) as u16, 0, &header(i, 2), &[i as u8, 1]).unwrap() {
            assert_eq!(w.write_chunk(false).unwrap().len(), 3);
        }
    }
    let last = w.write_chunk(true).unwrap();
    assert_eq!(last.len(), 1);
    assert_eq!((last[0].source, last[0].seq), (0, 6));
    drop(w);
    let got = read_all(&dir);
    assert_eq!(got.len(), 7);
    for (i, (source, seq, payload)) in got.into_iter().enumerate() {
        assert_eq!((source, seq, payload), ((i % 2) as u16, i as u64, vec![i as u8, 1]));
    }
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn written_locations_point_at_the_frames_in_the_file() {
    let dir = tmpdir("locs");
    let (mut w, _) = DatasetWriter::open(&dir, 2, FsyncPolicy::Never).unwrap();
    w.append(3, 1, &header(10, 3), &[7, 8, 9]).unwrap();
    w.append(3, 2, &header(11, 1), &[5]).unwrap();
    let written = w.write_chunk(false).unwrap();
    let bytes = fs::read(segments(&dir).unwrap().pop().unwrap()).unwrap();
    for (r, payload) in written.iter().zip([&[7u8, 8, 9][..], &[5]]) {
        let frame = &bytes[r.loc.offset as usize..(r.loc.offset + r.loc.len as u64) as usize];
        let (h, _, p) = proto::wire::decode_frame(frame).unwrap();
        assert_eq!((h.seq, p), (r.seq, payload));
    }
    assert_eq!((written[0].slot, written[1].slot), (1, 2));
    let mut scanned = Vec::new();
    scan_segment(&segments(&dir).unwrap()[0], |r| scanned.push((r.frame_offset, r.frame_len))).unwrap();
    assert_eq!(scanned, written.iter().map(|r| (r.loc.offset, r.loc.len)).collect::<Vec<_>>());
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn a_torn_tail_is_truncated_and_appending_continues_after_the_last_good_chunk() {
    let dir = tmpdir("torn");
    let (mut w, _) = DatasetWriter::open(&dir, 2, FsyncPolicy::Chunk).unwrap();
    for i in 0..4u64 {
        if w.append(0, 0, &header(i, 1), &[i as u8]).unwrap() {
            w.write_chunk(false).unwrap();
        }
    }
    drop(w);
    let seg = segments(&dir).unwrap().pop().unwrap();
    let good = fs::metadata(&seg).unwrap().len();
    // Half a chunk, as a crash in the middle of a write leaves it.
    let mut f = OpenOptions::new().append(true).open(&seg).unwrap();
    f.write_all(&CHUNK_MAGIC.to_le_bytes()).unwrap();
    f.write_all(&[2, 0, 0, 0, 99]).unwrap();
    drop(f);
    let (mut w, report) = DatasetWriter::open(&dir, 2, FsyncPolicy::Chunk).unwrap();
    assert_eq!((report.records, report.torn_tail_bytes), (4, 9));
    assert_eq!(fs::metadata(&seg).unwrap().len(), good);
    w.append(0, 0, &header(4, 1), &[4]).unwrap();
    w.write_chunk(true).unwrap();
    assert_eq!(read_all(&dir).iter().map(|r| r.1).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4]);
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn a_chunk_still_open_when_the_writer_dies_reads_as_a_torn_tail_and_only_whole_chunks_come_back() {
    let dir = tmpdir("open-chunk");
    let (mut w, _) = DatasetWriter::open(&dir, 8, FsyncPolicy::Never).unwrap();
    // Four of these pass the gather size: each chunk reaches the file before it is finished.
    let big = vec![5u8; 300 << 10];
    for i in 0..4u64 {
        assert!(!w.append(0, 0, &header(i, big.len()), &big).unwrap());
    }
    let seg = segments(&dir).unwrap().pop().unwrap();
    assert!(fs::metadata(&seg).unwrap().len() > 1 << 20, "the open chunk is partly written");
    assert_eq!(scan_segment(&seg, |_| {}).unwrap().records, 0, "an unfinished chunk holds no record");
    assert_eq!(w.write_chunk(false).unwrap().len(), 4);
    let whole = fs::metadata(&seg).unwrap().len();
    for i in 4..8u64 {
        w.append(0, 0, &header(i, big.len()), &big).unwrap();
    }
    assert!(fs::metadata(&seg).unwrap().len() > whole);
    // As a kill -9 leaves it: the second chunk has its placeholder header only.
    drop(w);
    let report = scan_segment(&seg, |_| {}).unwrap();
    assert_eq!((report.records, report.valid_end), (4, whole));
    assert!(report.damaged.is_empty() && report.torn_tail_bytes > 0, "{report:?}");
    let (mut w, _) = DatasetWriter::open(&dir, 8, FsyncPolicy::Never).unwrap();
    assert_eq!(fs::metadata(&seg).unwrap().len(), whole, "the torn tail is cut");
    w.append(0, 0, &header(4, 1), &[9]).unwrap();
    w.write_chunk(true).unwrap();
    let got = read_all(&dir);
    assert_eq!(got.iter().map(|r| r.1).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4]);
    assert!(got[..4].iter().all(|r| r.2 == big) && got[4].2 == [9]);
    let _ = fs::remove_dir_all(&dir);
}

/// A segment of three one-record chunks (payload 4 bytes each), seqs 0, 1, 2, with one bit
/// flipped in the body of chunk `bad`; returns the dataset folder, the segment and the
/// offset where chunk `bad` starts.
fn three_chunks_one_flipped(name: &str, bad: usize) -> (PathBuf, PathBuf, u64) {
    let dir = tmpdir(name);
    let (mut w, _) = DatasetWriter::open(&dir, 1, FsyncPolicy::Never).unwrap();
    for i in 0..3u64 {
        w.append(0, 0, &header(i, 4), &[1, 2, 3, 4]).unwrap();
        w.write_chunk(false).unwrap();
    }
    drop(w);
    let seg = segments(&dir).unwrap().pop().unwrap();
    let mut bytes = fs::read(&seg).unwrap();
    let chunk = 16 + 8 + 40 + 4;
    let start = 8 + bad * chunk;
    bytes[start + 16 + 10] ^= 0x10;
    fs::write(&seg, &bytes).unwrap();
    (dir, seg, start as u64)
}

#[test]
fn a_bad_chunk_in_the_middle_is_damage_and_the_chunks_after_it_stay_readable() {
    let (dir, seg, at) = three_chunks_one_flipped("crcmid", 1);
    let mut seqs = Vec::new();
    let report = scan_segment(&seg, |r| seqs.push(r.header.seq)).unwrap();
    assert_eq!(seqs, vec![0, 2], "the chunk after the damage is read");
    assert_eq!((report.chunks, report.torn_tail_bytes), (2, 0));
    assert_eq!(report.damaged, vec![Damage { offset: at, bytes: 16 + 8 + 40 + 4, kind: DamageKind::Unreadable }]);
    let _ = fs::remove_dir_all(&dir);
}

const ONE_RECORD_CHUNK: u64 = 16 + 8 + 40 + 4;

#[test]
fn a_whole_last_chunk_that_fails_its_crc_is_damage_refused_or_passed_over_into_a_new_segment_and_never_cut() {
    let (dir, seg, at) = three_chunks_one_flipped("crclast", 2);
    let before = fs::read(&seg).unwrap();
    assert_eq!(before.len() as u64, at + ONE_RECORD_CHUNK, "the bad chunk is the last, and all its bytes are there");
    let mut seqs = Vec::new();
    let report = scan_segment(&seg, |r| seqs.push(r.header.seq)).unwrap();
    assert_eq!((seqs, report.chunks, report.valid_end), (vec![0, 1], 2, at));
    assert_eq!(report.damaged, vec![Damage { offset: at, bytes: ONE_RECORD_CHUNK, kind: DamageKind::BadChunk }]);
    assert_eq!((report.torn_tail_bytes, report.torn_tail_offset, report.describe_torn_tail()), (0, before.len() as u64, None), "not a torn tail");
    // The index of the dataset sees it too (the server refuses a dataset with damage).
    let (_, damaged, _) = crate::index::Index::load_checked(&dir).unwrap();
    assert_eq!(damaged, vec![(seg.clone(), report.damaged.clone())]);
    // By default the dataset is refused, naming the file and the offset; nothing is cut.
    let err = DatasetWriter::open(&dir, 1, FsyncPolicy::Chunk).err().expect("refused");
    assert!(matches!(err, StoreError::Damaged { .. }), "{err}");
    let err = err.to_string();
    assert!(
        err.contains(&seg.display().to_string()) && err.contains(&format!("offset {at}")) && err.contains("not a torn write") && err.contains("on_damage"),
        "{err}"
    );
    assert_eq!(fs::read(&seg).unwrap(), before, "nothing truncated");
    // Told to, the writer appends into a new segment and keeps the damaged one byte for byte.
    let (mut w, report) = DatasetWriter::open_with(&dir, 1, FsyncPolicy::Chunk, true).unwrap();
    assert_eq!(report.torn_tail_bytes, 0);
    w.append(0, 0, &header(3, 4), &[1, 2, 3, 4]).unwrap();
    w.write_chunk(true).unwrap();
    drop(w);
    assert_eq!(fs::read(&seg).unwrap(), before, "the damaged file is kept as it is");
    assert_eq!(segments(&dir).unwrap().len(), 2);
    assert_eq!(read_all(&dir).iter().map(|r| r.1).collect::<Vec<_>>(), vec![0, 1, 3]);
    // A closed segment now: still damage, at the same place.
    let (_, damaged, _) = crate::index::Index::load_checked(&dir).unwrap();
    assert_eq!(damaged, vec![(seg.clone(), vec![Damage { offset: at, bytes: ONE_RECORD_CHUNK, kind: DamageKind::BadChunk }])]);
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn only_a_chunk_cut_short_by_the_end_of_the_file_is_a_torn_tail_named_by_file_and_offset() {
    type Cut = (&'static str, fn(&mut Vec<u8>, usize));
    let cuts: [Cut; 4] = [
        ("the body cut short", |b, _| b.truncate(b.len() - 3)),
        ("the header cut short", |b, at| b.truncate(at + 10)),
        ("the declared length past the end", |b, at| b[at + 8] = b[at + 8].wrapping_add(1)),
        // The writer writes a header over the placeholder magic last: a write that stopped
        // between the two left the rest of the header but no magic.
        ("no magic yet", |b, at| b[at..at + 4].fill(0)),
    ];
    for (what, cut) in cuts {
        let (dir, seg, at) = three_chunks_one_flipped("cut", 0);
        // Chunk 0's flip undone: the file is clean but for what `cut` does to the last chunk.
        let mut bytes = fs::read(&seg).unwrap();
        bytes[8 + 16 + 10] ^= 0x10;
        let last = at as usize + 2 * ONE_RECORD_CHUNK as usize;
        cut(&mut bytes, last);
        fs::write(&seg, &bytes).unwrap();
        let report = scan_segment(&seg, |_| {}).unwrap();
        assert!(report.damaged.is_empty(), "{what}: {report:?}");
        assert_eq!((report.records, report.torn_tail_offset, report.torn_tail_bytes), (2, last as u64, (bytes.len() - last) as u64), "{what}");
        let said = report.describe_torn_tail().expect("a torn tail");
        assert!(said.contains(&seg.display().to_string()) && said.contains(&format!("offset {last}")), "{what}: {said}");
        // Opening for append cuts it, and appending goes on in the same segment.
        let (mut w, opened) = DatasetWriter::open(&dir, 1, FsyncPolicy::Chunk).unwrap();
        assert_eq!((opened.segment.clone(), opened.torn_tail_offset), (seg.clone(), last as u64), "{what}");
        assert_eq!(fs::metadata(&seg).unwrap().len(), last as u64, "{what}: cut where the torn tail starts");
        w.append(0, 0, &header(2, 4), &[1, 2, 3, 4]).unwrap();
        w.write_chunk(true).unwrap();
        drop(w);
        assert_eq!(read_all(&dir).iter().map(|r| r.1).collect::<Vec<_>>(), vec![0, 1, 2], "{what}");
        assert_eq!(segments(&dir).unwrap().len(), 1, "{what}");
        let _ = fs::remove_dir_all(&dir);
    }
}

#[test]
fn a_torn_tail_of_a_closed_segment_is_damage_at_the_offset_where_it_starts() {
    let (dir, seg, at) = three_chunks_one_flipped("closedtail", 2);
    let mut bytes = fs::read(&seg).unwrap();
    bytes.truncate(bytes.len() - 5);
    fs::write(&seg, &bytes).unwrap();
    let report = scan_segment(&seg, |_| {}).unwrap();
    assert_eq!((report.torn_tail_offset, report.torn_tail_bytes), (at, ONE_RECORD_CHUNK - 5));
    let closed = report.of_closed_segment();
    assert_eq!((closed.torn_tail_bytes, closed.describe_torn_tail()), (0, None));
    assert_eq!(closed.damaged, vec![Damage { offset: at, bytes: ONE_RECORD_CHUNK - 5, kind: DamageKind::ClosedTail }]);
    assert!(describe_damage(&closed.damaged).contains(&format!("offset {at}")));
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn segment_names_parse_only_as_the_writer_writes_them() {
    assert_eq!(segment_number("segment-000000.tds"), Some(0));
    assert_eq!(segment_number("segment-999999.tds"), Some(999_999));
    assert_eq!(segment_number("segment-1000000.tds"), Some(1_000_000));
    assert_eq!(segment_number(&segment_name(u32::MAX)), Some(u32::MAX));
    for bad in ["segment-12.tds", "segment-0000001.tds", "segment-+00001.tds", "segment-abcdef.tds", "segment-4294967296.tds", "segment-000001.TDS", "x.tds"] {
        assert_eq!(segment_number(bad), None, "{bad}");
    }
}

/// A step of slot 0 (the index skips records that are not steps).
fn step() -> Vec<u8> {
    use proto::wire::{encode_step, ActionKind, ObsKind, StepMeta};
    let meta = StepMeta {
        lease_id: 0,
        episode: 0,
        step_in_episode: 0,
        slot: 0,
        reward: 0.0,
        discount: 1.0,
        flags: 0,
        obs_kind: ObsKind::F32Vector,
        action_kind: ActionKind::Discrete,
        obs_len: 4,
        action_len: 1,
    };
    let mut payload = vec![0u8; meta.payload_len()];
    encode_step(&meta, &[0u8; 4], &[1.0], &mut payload).unwrap();
    payload
}

/// Appends steps `seqs` one per chunk, one chunk per segment.
fn append_one_per_segment(w: &mut DatasetWriter, seqs: std::ops::Range<u64>) {
    w.set_segment_bytes(8);
    let payload = step();
    for i in seqs {
        w.append(0, 0, &header(i, payload.len()), &payload).unwrap();
        w.write_chunk(false).unwrap();
    }
}

/// Writes steps `0..n`, one chunk per segment.
fn one_chunk_segments(dir: &Path, n: u64) {
    let (mut w, _) = DatasetWriter::open(dir, 1, FsyncPolicy::Never).unwrap();
    append_one_per_segment(&mut w, 0..n);
}

#[test]
fn segments_are_read_in_the_order_of_their_numbers_and_a_stray_far_from_them_is_refused() {
    let dir = tmpdir("stray");
    one_chunk_segments(&dir, 3);
    assert_eq!(segments(&dir).unwrap(), (0..3).map(|i| segment_path(&dir, i)).collect::<Vec<_>>());
    // A stray empty segment far from the others.
    let stray = segment_path(&dir, 999_999);
    fs::write(&stray, b"").unwrap();
    let listing =
        |dir: &Path| fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect::<std::collections::BTreeSet<_>>();
    let before = listing(&dir);
    let gaps = segment_files(&dir).unwrap().gaps();
    assert_eq!(gaps, vec![SegmentGap { path: stray.clone(), number: 999_999, missing_from: 3 }]);
    for err in [gaps[0].error(), DatasetWriter::open(&dir, 1, FsyncPolicy::Never).err().expect("refused")] {
        assert!(matches!(err, StoreError::OutOfSequence { .. }), "{err}");
        let err = err.to_string();
        assert!(err.contains(&stray.display().to_string()) && err.contains("segment-000003.tds to segment-999998.tds") && err.contains("move it out"), "{err}");
    }
    assert_eq!((listing(&dir), fs::metadata(&stray).unwrap().len()), (before, 0), "nothing written");
    // The server's index reads on past it, as damage of the stray (refused by default).
    let (index, damaged, _) = crate::index::Index::load_checked(&dir).unwrap();
    assert_eq!(index.len, 3);
    assert_eq!(damaged, vec![(stray.clone(), vec![Damage { offset: 0, bytes: 0, kind: DamageKind::AfterGap { missing_from: 3, number: 999_999 } }])]);
    // Told to go on, the writer appends into a new segment after the stray, which is kept;
    // segment-1000000 sorts before segment-999999 as a name, not as a number.
    let (mut w, _) = DatasetWriter::open_with(&dir, 1, FsyncPolicy::Never, true).unwrap();
    append_one_per_segment(&mut w, 3..5);
    drop(w);
    assert_eq!(fs::metadata(&stray).unwrap().len(), 0, "the stray is kept as it is");
    let numbers: Vec<u32> = segment_files(&dir).unwrap().files.iter().map(|f| f.0).collect();
    assert_eq!(numbers, vec![0, 1, 2, 999_999, 1_000_000, 1_000_001]);
    let mut seqs = Vec::new();
    for (_, seg) in segment_files(&dir).unwrap().files {
        scan_segment(&seg, |r| seqs.push(r.header.seq)).unwrap();
    }
    assert_eq!(seqs, vec![0, 1, 2, 3, 4], "read in the order they were written");
    let (index, damaged, _) = crate::index::Index::load_checked(&dir).unwrap();
    assert_eq!((index.len, damaged.len()), (5, 1));
    assert_eq!((0..index.stream_len(0)).map(|p| index.seq(0, p)).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4]);
    // The newest segment no longer follows the break: the next writer goes on in it.
    let (mut w, _) = DatasetWriter::open_with(&dir, 1, FsyncPolicy::Never, true).unwrap();
    w.append(0, 0, &header(5, 1), &[5]).unwrap();
    w.write_chunk(true).unwrap();
    drop(w);
    assert_eq!(fs::metadata(&stray).unwrap().len(), 0);
    assert_eq!(segment_files(&dir).unwrap().files.len(), 6, "no segment added");
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn a_missing_segment_is_a_break_in_the_sequence_named_by_the_segment_after_it() {
    for gone in [0u32, 1] {
        let dir = tmpdir(&format!("gone{gone}"));
        one_chunk_segments(&dir, 4);
        fs::remove_file(segment_path(&dir, gone)).unwrap();
        let after = segment_path(&dir, gone + 1);
        let err = DatasetWriter::open(&dir, 1, FsyncPolicy::Never).err().expect("refused").to_string();
        assert!(err.contains(&after.display().to_string()) && err.contains(&format!("segment-{gone:06}.tds is missing")), "{err}");
        assert_eq!(segments(&dir).unwrap().len(), 3, "listed in order, the break passed over");
        let (index, damaged, _) = crate::index::Index::load_checked(&dir).unwrap();
        assert_eq!(index.len, 3);
        assert_eq!(damaged, vec![(after, vec![Damage { offset: 0, bytes: 0, kind: DamageKind::AfterGap { missing_from: gone, number: gone + 1 } }])]);
        // Told to go on, appending continues in the newest segment (it does not follow the break).
        let (mut w, _) = DatasetWriter::open_with(&dir, 1, FsyncPolicy::Never, true).unwrap();
        w.append(0, 0, &header(4, 1), &[4]).unwrap();
        w.write_chunk(true).unwrap();
        drop(w);
        assert_eq!(segment_files(&dir).unwrap().files.last().map(|f| f.0), Some(3));
        let _ = fs::remove_dir_all(&dir);
    }
}

#[test]
fn a_roll_cut_inside_the_new_segments_magic_is_a_torn_tail_and_other_short_bytes_are_not_a_segment() {
    for cut in 1..SEGMENT_MAGIC.len() {
        let dir = tmpdir("magiccut");
        one_chunk_segments(&dir, 2);
        let new = segment_path(&dir, 2);
        fs::write(&new, &SEGMENT_MAGIC[..cut]).unwrap();
        let (mut w, report) = DatasetWriter::open(&dir, 1, FsyncPolicy::Never).unwrap();
        assert_eq!((report.torn_tail_bytes, report.valid_end, report.damaged.len()), (cut as u64, 0, 0), "{cut} bytes of the magic");
        let payload = step();
        w.append(0, 0, &header(2, payload.len()), &payload).unwrap();
        w.write_chunk(true).unwrap();
        drop(w);
        assert_eq!(&fs::read(&new).unwrap()[..8], SEGMENT_MAGIC, "the magic written anew");
        assert_eq!(crate::index::Index::load(&dir).unwrap().len, 3, "nothing stored is lost");
        let _ = fs::remove_dir_all(&dir);
    }
    let dir = tmpdir("shortjunk");
    one_chunk_segments(&dir, 2);
    fs::write(segment_path(&dir, 2), b"TDX").unwrap();
    assert!(matches!(DatasetWriter::open(&dir, 1, FsyncPolicy::Never).err(), Some(StoreError::NotASegment { .. })));
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn names_that_look_like_segments_but_do_not_parse_are_refused_naming_them() {
    for bad in ["segment-12.tds", "segment-0000001.tds", "segment-abc.tds", "notes.TDS", "segment-000001.tds.bak", "segment-000001"] {
        let dir = tmpdir("badname");
        one_chunk_segments(&dir, 2);
        let path = dir.join(bad);
        fs::write(&path, SEGMENT_MAGIC).unwrap();
        let errors = [
            segments(&dir).unwrap_err(),
            DatasetWriter::open_with(&dir, 1, FsyncPolicy::Never, true).err().expect("refused"),
            crate::index::Index::load_checked(&dir).expect_err("refused"),
        ];
        for err in errors {
            assert!(matches!(err, StoreError::BadSegmentName { .. }), "{bad}: {err}");
            let err = err.to_string();
            assert!(err.contains(&path.display().to_string()) && err.contains("move it out"), "{bad}: {err}");
        }
        let _ = fs::remove_dir_all(&dir);
    }
    // What else a dataset folder holds is no segment and is left alone.
    let dir = tmpdir("goodnames");
    one_chunk_segments(&dir, 2);
    for other in ["segment-000000.idx", "segment-000001.idx.tmp", "meta.json.tmp", "notes.txt"] {
        fs::write(dir.join(other), b"x").unwrap();
    }
    assert_eq!(segments(&dir).unwrap().len(), 2);
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn a_damaged_segment_is_never_truncated_and_is_appended_to_only_in_a_new_segment_when_told() {
    let (dir, seg, at) = three_chunks_one_flipped("crcopen", 1);
    let before = fs::read(&seg).unwrap();
    let err = DatasetWriter::open(&dir, 1, FsyncPolicy::Chunk).err().expect("refused").to_string();
    assert!(err.contains(&seg.display().to_string()) && err.contains(&format!("offset {at}")) && err.contains("on_damage"), "{err}");
    assert_eq!(fs::read(&seg).unwrap(), before, "nothing truncated");
    let (mut w, _) = DatasetWriter::open_with(&dir, 1, FsyncPolicy::Chunk, true).unwrap();
    w.append(0, 0, &header(3, 4), &[1, 2, 3, 4]).unwrap();
    w.write_chunk(true).unwrap();
    drop(w);
    assert_eq!(fs::read(&seg).unwrap(), before, "the damaged file is kept as it is");
    assert_eq!(segments(&dir).unwrap().len(), 2);
    assert_eq!(read_all(&dir).iter().map(|r| r.1).collect::<Vec<_>>(), vec![0, 2, 3]);
    let _ = fs::remove_dir_all(&dir);
}

fn meta(name: &str) -> DatasetMeta {
    DatasetMeta {
        name: name.into(),
        env: "toy/corridor".into(),
        obs: proto::control::ObsSpec::Vector { dim: 2 },
        action: proto::control::ActionSpec::Discrete { n: 2 },
        sources: vec![],
        render: String::new(),
        run: ProducingRun::default(),
        regime: None,
        steps: 0,
        episodes: 0,
        next_seq: Default::default(),
    }
}

#[test]
fn a_dataset_is_created_whole_and_a_crashed_creation_leaves_no_dataset_folder() {
    let root = tmpdir("create");
    let dir = root.join("d");
    // A creation that crashed half-way left only its hidden folder behind.
    fs::create_dir_all(root.join(".d.creating")).unwrap();
    fs::write(root.join(".d.creating").join("segment-000000.tds"), SEGMENT_MAGIC).unwrap();
    assert!(!dir.exists());
    create_dataset(&dir, &meta("d")).unwrap();
    assert_eq!(DatasetMeta::load(&dir).unwrap(), Some(meta("d")));
    assert_eq!(segments(&dir).unwrap().len(), 1);
    assert!(!root.join(".d.creating").exists());
    assert_eq!(orphaned_segments(&dir).unwrap(), None, "a whole dataset has its metadata");
    let _ = fs::remove_dir_all(&root);
}

#[test]
fn segments_without_metadata_are_told_apart_from_an_empty_leftover_folder() {
    let dir = tmpdir("orphan");
    let (mut w, _) = DatasetWriter::open(&dir, 1, FsyncPolicy::Never).unwrap();
    assert_eq!(orphaned_segments(&dir).unwrap(), Some(0), "only the segment magic: nothing stored");
    w.append(0, 0, &header(0, 1), &[1]).unwrap();
    w.write_chunk(false).unwrap();
    assert_eq!(orphaned_segments(&dir).unwrap(), Some(1));
    meta("orphan").save(&dir).unwrap();
    assert_eq!(orphaned_segments(&dir).unwrap(), None);
    let _ = fs::remove_dir_all(&dir);
}
