//! The replay's write-ahead log: every transitions sample the learner takes is appended to a
//! segment file before it enters the replay, so that a restarted learner rebuilds the same replay
//! (and TD-MPC's same sub-trajectory streams) by taking the same samples again in the same order.
//!
//! Why a log and not a snapshot of the replay: a checkpoint then costs one `fsync` of what was
//! appended since the last one (O(new data)), not a rewrite of the whole replay (O(replay));
//! Reverb's table checkpoints are the snapshot shape. Each sample is one `write(2)` of a whole
//! entry, unbuffered, so a learner killed with SIGKILL loses nothing that it had logged (the page
//! cache outlives the process); the fsync on the checkpoint cadence is for the machine going down.
//!
//! Layout of `segment-NNNNNN.log`: a 24-byte header (magic, record stride, observation and action
//! lengths), then entries `[payload bytes: u32][CRC-32 of payload: u32][payload]`, the payload
//! being `actor: u32, skipped: u32, actor_env_steps: u64` and the sample's records as
//! little-endian f32. Reading stops at the first entry that is torn or fails its checksum: the
//! segment is cut there (the damage reported with file and offset, never loaded as data) and any
//! later segments are set aside as `*.after-damage`, since a gap would join unrelated transitions.
//!
//! Three formats, told apart by the magic. `CASHRPL3` segments (written now) hold records of the
//! current [`TransitionLayout`], actions in [-1, 1] as the actor decided them and the `cached`
//! flag. The two before it lack the flag, one float per record fewer, and are read with it 0 (no
//! cached policy acted before it was recorded): `CASHRPL2` segments, actions in [-1, 1], and
//! `CASHRPL1` segments, written by actors that recorded the environment's bounds, read with
//! [`Entry::env_bounds`] set, for the learner to map back as it did then. A log whose last
//! segment is of an earlier format continues in a new segment.

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use cash_proto::TransitionLayout;
use serde::{Deserialize, Serialize};

/// A segment's format, named by its magic (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Format {
    /// `CASHRPL1`: actions in the environment's bounds, no `cached` flag.
    EnvBounds,
    /// `CASHRPL2`: actions in [-1, 1], no `cached` flag.
    Untagged,
    /// `CASHRPL3`, written now: the current layout.
    Tagged,
}

impl Format {
    const ALL: [Format; 3] = [Format::EnvBounds, Format::Untagged, Format::Tagged];

    fn magic(self) -> &'static [u8; 8] {
        match self {
            Format::EnvBounds => b"CASHRPL1",
            Format::Untagged => b"CASHRPL2",
            Format::Tagged => b"CASHRPL3",
        }
    }

    /// Floats per record of `layout` in a segment of this format.
    fn stride(self, layout: TransitionLayout) -> usize {
        match self {
            Format::Tagged => layout.stride(),
            Format::EnvBounds | Format::Untagged => layout.stride() - 1,
        }
    }
}
const HEADER_BYTES: u64 = 24;
const ENTRY_HEAD: usize = 8;
const PAYLOAD_HEAD: usize = 16;
/// A segment is closed and a new one started past this size, so that no file grows without
/// bound and a damaged one costs only its own tail.
const SEGMENT_BYTES: u64 = 64 << 20;

/// What a transitions sample says besides its records.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleHead {
    /// The actor that sent it.
    pub actor: u32,
    /// Agent steps inside the sample's span that carry no record (diverged physics).
    pub skipped: u32,
    /// The actor's env-step counter after the sample.
    pub actor_env_steps: u64,
}

/// One logged transitions sample, as the actor sent it.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    /// Who sent it and where its stream stands.
    pub head: SampleHead,
    /// The records, `stride` floats each.
    pub records: Vec<f32>,
    /// The records' actions are in the environment's bounds, not in [-1, 1] (a segment of the
    /// first format).
    pub env_bounds: bool,
}

/// Where the log ends: the segment being written and how many entries the log holds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LogPosition {
    /// Index of the segment being appended to.
    pub segment: u32,
    /// Bytes of that segment, header included.
    pub offset: u64,
    /// Entries in the whole log.
    pub entries: u64,
}

/// What reading the log back found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Recovery {
    /// Entries read.
    pub entries: u64,
    /// Records in them.
    pub records: u64,
    /// The damage found, if any: file, offset and what was wrong (the log was cut there).
    pub damage: Option<String>,
}

/// The append side of the log; see the module documentation.
pub struct ReplayLog {
    dir: PathBuf,
    layout: TransitionLayout,
    file: File,
    position: LogPosition,
    buf: Vec<u8>,
}

fn segment_path(dir: &Path, index: u32) -> PathBuf {
    dir.join(format!("segment-{index:06}.log"))
}

fn io_err(path: &Path, what: &str, e: std::io::Error) -> anyhow::Error {
    anyhow::anyhow!("{}: {what}: {e}", path.display())
}

fn header_bytes(layout: TransitionLayout, format: Format) -> [u8; HEADER_BYTES as usize] {
    let mut h = [0u8; HEADER_BYTES as usize];
    h[..8].copy_from_slice(format.magic());
    h[8..12].copy_from_slice(&(format.stride(layout) as u32).to_le_bytes());
    h[12..16].copy_from_slice(&(layout.obs_dim as u32).to_le_bytes());
    h[16..20].copy_from_slice(&(layout.act_dim as u32).to_le_bytes());
    h
}

/// The segment indices in `dir`, in order.
fn segments(dir: &Path) -> anyhow::Result<Vec<u32>> {
    let mut found = Vec::new();
    let listing = std::fs::read_dir(dir).map_err(|e| io_err(dir, "cannot list", e))?;
    for entry in listing.flatten() {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if let Some(index) = name
            .strip_prefix("segment-")
            .and_then(|s| s.strip_suffix(".log"))
            .and_then(|s| s.parse().ok())
        {
            found.push(index);
        }
    }
    found.sort_unstable();
    Ok(found)
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().expect("four bytes"))
}

/// What reading one segment found: the length of its valid prefix, the damage past it, and
/// its format.
struct SegmentRead {
    valid: u64,
    damage: Option<String>,
    format: Format,
}

/// Reads one segment's entries into `each`.
fn read_segment(
    path: &Path,
    layout: TransitionLayout,
    each: &mut dyn FnMut(Entry),
    recovery: &mut Recovery,
) -> anyhow::Result<SegmentRead> {
    let mut bytes = Vec::new();
    File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(|e| io_err(path, "cannot read replay segment", e))?;
    let damage =
        |offset: usize, what: &str| Some(format!("{}: offset {offset}: {what}", path.display()));
    if bytes.len() < HEADER_BYTES as usize {
        // A header torn by a kill right after the segment was created: no entry yet.
        return Ok(SegmentRead {
            valid: 0,
            damage: damage(0, "torn segment header"),
            format: Format::Tagged,
        });
    }
    let format = Format::ALL
        .into_iter()
        .find(|&f| bytes[..HEADER_BYTES as usize] == header_bytes(layout, f));
    let Some(format) = format else {
        anyhow::bail!(
            "{}: not a replay segment of this run's transition layout (observation {}, action \
             {}); left as it is",
            path.display(),
            layout.obs_dim,
            layout.act_dim
        );
    };
    let stride = format.stride(layout);
    let mut each = |head, records: Vec<f32>| {
        let records = if stride == layout.stride() {
            records
        } else {
            // The flag that the earlier formats lack: no cached policy acted.
            records
                .chunks_exact(stride)
                .flat_map(|r| r.iter().copied().chain([0.0]))
                .collect()
        };
        each(Entry {
            head,
            records,
            env_bounds: format == Format::EnvBounds,
        })
    };
    let (valid, what) = read_entries(&bytes, stride, &mut each, recovery);
    Ok(SegmentRead {
        valid,
        damage: what.and_then(|(at, what)| damage(at, &what)),
        format,
    })
}

/// Reads the entries of a segment's `bytes` (header checked; records of `stride` floats) into
/// `each`; returns the length of the valid prefix and, where reading stopped early, the offset
/// and what was wrong there.
fn read_entries(
    bytes: &[u8],
    stride: usize,
    each: &mut dyn FnMut(SampleHead, Vec<f32>),
    recovery: &mut Recovery,
) -> (u64, Option<(usize, String)>) {
    let stride_bytes = stride * 4;
    let mut at = HEADER_BYTES as usize;
    while at < bytes.len() {
        if bytes.len() - at < ENTRY_HEAD {
            return (at as u64, Some((at, "torn entry header".into())));
        }
        let len = u32_at(bytes, at) as usize;
        let crc = u32_at(bytes, at + 4);
        let body = at + ENTRY_HEAD;
        if len < PAYLOAD_HEAD || !(len - PAYLOAD_HEAD).is_multiple_of(stride_bytes) {
            let what = format!("entry length {len} is not a whole number of records");
            return (at as u64, Some((at, what)));
        }
        if bytes.len() - body < len {
            return (at as u64, Some((at, "torn entry".into())));
        }
        let payload = &bytes[body..body + len];
        if crc32fast::hash(payload) != crc {
            return (at as u64, Some((at, "checksum mismatch".into())));
        }
        let records = payload[PAYLOAD_HEAD..]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("four bytes")))
            .collect::<Vec<_>>();
        recovery.entries += 1;
        recovery.records += (records.len() / stride) as u64;
        let head = SampleHead {
            actor: u32_at(payload, 0),
            skipped: u32_at(payload, 4),
            actor_env_steps: u64::from_le_bytes(payload[8..16].try_into().expect("eight bytes")),
        };
        each(head, records);
        at = body + len;
    }
    (at as u64, None)
}

/// Reads the log in `dir` without changing it (a tool's look at a run, which may be going on):
/// hands every valid entry to `each` in the order it was written and stops at the first damage,
/// which the recovery names (an entry being written now reads as torn).
pub fn read(
    dir: &Path,
    layout: TransitionLayout,
    mut each: impl FnMut(Entry),
) -> anyhow::Result<Recovery> {
    let mut recovery = Recovery::default();
    for index in segments(dir)? {
        let read = read_segment(&segment_path(dir, index), layout, &mut each, &mut recovery)?;
        if let Some(what) = read.damage {
            recovery.damage = Some(what);
            break;
        }
    }
    Ok(recovery)
}

impl ReplayLog {
    /// Opens the log in `dir` (created if missing), hands every valid entry to `each` in the
    /// order it was written, cuts the log at the first damage, and returns the log ready to
    /// append after the last valid entry.
    pub fn open(
        dir: &Path,
        layout: TransitionLayout,
        mut each: impl FnMut(Entry),
    ) -> anyhow::Result<(Self, Recovery)> {
        std::fs::create_dir_all(dir)
            .map_err(|e| io_err(dir, "cannot create replay directory", e))?;
        let mut recovery = Recovery::default();
        let indices = segments(dir)?;
        let mut last = (0u32, 0u64);
        for (n, &index) in indices.iter().enumerate() {
            let path = segment_path(dir, index);
            let read = read_segment(&path, layout, &mut each, &mut recovery)?;
            let mut valid = read.valid;
            if let Some(what) = read.damage {
                set_aside(dir, &indices[n + 1..])?;
                // A torn header holds no entry: the segment starts over.
                if valid < HEADER_BYTES {
                    valid = 0;
                }
                cut(&path, valid)?;
                recovery.damage = Some(what);
            }
            last = (index, valid);
            if read.format != Format::Tagged && valid >= HEADER_BYTES {
                // Entries of the current format never go into a segment of an earlier one.
                last = (index + 1, 0);
            }
            if recovery.damage.is_some() {
                break;
            }
        }
        let (segment, offset) = last;
        let path = segment_path(dir, segment);
        let mut file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| io_err(&path, "cannot open replay segment", e))?;
        if offset == 0 {
            file.write_all(&header_bytes(layout, Format::Tagged))
                .map_err(|e| io_err(&path, "cannot write replay segment header", e))?;
            sync_dir(dir)?;
        }
        let log = Self {
            dir: dir.to_owned(),
            layout,
            file,
            position: LogPosition {
                segment,
                offset: offset.max(HEADER_BYTES),
                entries: recovery.entries,
            },
            buf: Vec::new(),
        };
        Ok((log, recovery))
    }

    /// Where the log ends now.
    pub fn position(&self) -> LogPosition {
        self.position
    }

    /// Appends one sample in one write (see the module documentation for why unbuffered).
    pub fn append(&mut self, head: SampleHead, records: &[f32]) -> anyhow::Result<()> {
        debug_assert_eq!(records.len() % self.layout.stride(), 0);
        if self.position.offset >= SEGMENT_BYTES {
            self.roll()?;
        }
        self.buf.clear();
        encode_entry(&mut self.buf, head, records);
        self.file
            .write_all(&self.buf)
            .map_err(|e| io_err(&self.current(), "cannot append to replay segment", e))?;
        self.position.offset += self.buf.len() as u64;
        self.position.entries += 1;
        Ok(())
    }

    /// Makes everything appended so far durable and returns the position it reaches.
    pub fn sync(&mut self) -> anyhow::Result<LogPosition> {
        self.file
            .sync_data()
            .map_err(|e| io_err(&self.current(), "cannot fsync replay segment", e))?;
        Ok(self.position)
    }

    fn current(&self) -> PathBuf {
        segment_path(&self.dir, self.position.segment)
    }

    /// Closes the full segment (durably) and starts the next.
    fn roll(&mut self) -> anyhow::Result<()> {
        self.sync()?;
        self.position.segment += 1;
        let path = self.current();
        self.file = OpenOptions::new()
            .create_new(true)
            .append(true)
            .open(&path)
            .map_err(|e| io_err(&path, "cannot create replay segment", e))?;
        self.file
            .write_all(&header_bytes(self.layout, Format::Tagged))
            .map_err(|e| io_err(&path, "cannot write replay segment header", e))?;
        self.position.offset = HEADER_BYTES;
        sync_dir(&self.dir)
    }
}

fn cut(path: &Path, len: u64) -> anyhow::Result<()> {
    let file = OpenOptions::new()
        .write(true)
        .open(path)
        .map_err(|e| io_err(path, "cannot open damaged replay segment", e))?;
    file.set_len(len)
        .and_then(|()| file.sync_all())
        .map_err(|e| io_err(path, "cannot cut damaged replay segment", e))
}

/// Renames segments that follow a damaged one out of the log's way, keeping their bytes.
fn set_aside(dir: &Path, indices: &[u32]) -> anyhow::Result<()> {
    for &index in indices {
        let path = segment_path(dir, index);
        let aside = path.with_extension("log.after-damage");
        std::fs::rename(&path, &aside).map_err(|e| io_err(&path, "cannot set segment aside", e))?;
    }
    Ok(())
}

fn sync_dir(dir: &Path) -> anyhow::Result<()> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| io_err(dir, "cannot fsync replay directory", e))
}

/// Appends one entry to `out`: payload length, CRC-32 of the payload, then the payload (the
/// head's three counts and `records`, little-endian).
fn encode_entry(out: &mut Vec<u8>, head: SampleHead, records: &[f32]) {
    let len = PAYLOAD_HEAD + 4 * records.len();
    let start = out.len();
    out.reserve(ENTRY_HEAD + len);
    out.extend_from_slice(&(len as u32).to_le_bytes());
    out.extend_from_slice(&[0; 4]);
    out.extend_from_slice(&head.actor.to_le_bytes());
    out.extend_from_slice(&head.skipped.to_le_bytes());
    out.extend_from_slice(&head.actor_env_steps.to_le_bytes());
    for x in records {
        out.extend_from_slice(&x.to_le_bytes());
    }
    let crc = crc32fast::hash(&out[start + ENTRY_HEAD..]);
    out[start + 4..start + ENTRY_HEAD].copy_from_slice(&crc.to_le_bytes());
}

/// The bytes of a segment of the earlier `format` that holds `entries` of the current `layout`,
/// each record written without its `cached` flag, the float those formats lack: what a learner
/// of that format left.
#[cfg(test)]
pub(crate) fn earlier_segment(
    layout: TransitionLayout,
    format: Format,
    entries: &[(SampleHead, &[f32])],
) -> Vec<u8> {
    let mut bytes = header_bytes(layout, format).to_vec();
    for &(head, records) in entries {
        let untagged: Vec<f32> = records
            .chunks_exact(layout.stride())
            .flat_map(|r| &r[..layout.cached()])
            .copied()
            .collect();
        encode_entry(&mut bytes, head, &untagged);
    }
    bytes
}

#[cfg(test)]
mod tests {
    use super::*;

    const LAYOUT: TransitionLayout = TransitionLayout {
        obs_dim: 2,
        act_dim: 1,
    };

    fn entry(i: u32, records: usize) -> Entry {
        Entry {
            head: SampleHead {
                actor: i % 2,
                skipped: i % 3,
                actor_env_steps: u64::from(i) * 10,
            },
            records: (0..records * LAYOUT.stride())
                .map(|k| i as f32 + k as f32 / 100.0)
                .collect(),
            env_bounds: false,
        }
    }

    fn append(log: &mut ReplayLog, e: &Entry) {
        log.append(e.head, &e.records).unwrap();
    }

    fn read_all(dir: &Path) -> (Vec<Entry>, Recovery, LogPosition) {
        let mut got = Vec::new();
        let (log, recovery) = ReplayLog::open(dir, LAYOUT, |e| got.push(e)).unwrap();
        (got, recovery, log.position())
    }

    #[test]
    fn entries_come_back_in_order_across_reopenings() {
        let tmp = tempfile::tempdir().unwrap();
        let written: Vec<Entry> = (0..20).map(|i| entry(i, 1 + i as usize % 4)).collect();
        for chunk in written.chunks(7) {
            let (mut log, _) = ReplayLog::open(tmp.path(), LAYOUT, |_| {}).unwrap();
            for e in chunk {
                append(&mut log, e);
            }
            log.sync().unwrap();
        }
        let (got, recovery, position) = read_all(tmp.path());
        assert_eq!(got, written);
        assert_eq!(recovery.damage, None);
        assert_eq!(position.entries, 20);
        assert_eq!(
            recovery.records,
            written
                .iter()
                .map(|e| e.records.len() / LAYOUT.stride())
                .sum::<usize>() as u64
        );
    }

    /// A log of five entries whose last one a kill tore in the middle of its write (as a
    /// running learner's may be, too); its segment.
    fn torn_log(dir: &Path) -> PathBuf {
        let (mut log, _) = ReplayLog::open(dir, LAYOUT, |_| {}).unwrap();
        for i in 0..5 {
            append(&mut log, &entry(i, 2));
        }
        let path = segment_path(dir, 0);
        let len = std::fs::metadata(&path).unwrap().len();
        cut(&path, len - 7).unwrap();
        path
    }

    #[test]
    fn a_torn_tail_is_cut_at_the_last_whole_entry() {
        let tmp = tempfile::tempdir().unwrap();
        torn_log(tmp.path());
        let (got, recovery, _) = read_all(tmp.path());
        assert_eq!(got.len(), 4);
        assert!(recovery.damage.unwrap().contains("torn entry"));
        // Appending continues after the cut, and the next reading is clean.
        let (mut log, _) = ReplayLog::open(tmp.path(), LAYOUT, |_| {}).unwrap();
        append(&mut log, &entry(9, 1));
        let (got, recovery, _) = read_all(tmp.path());
        assert_eq!(got.last().unwrap(), &entry(9, 1));
        assert_eq!((got.len(), recovery.damage), (5, None));
    }

    #[test]
    fn reading_alone_stops_at_a_torn_tail_and_leaves_the_log_as_it_is() {
        let tmp = tempfile::tempdir().unwrap();
        let path = torn_log(tmp.path());
        let before = std::fs::read(&path).unwrap();
        let mut got = Vec::new();
        let recovery = read(tmp.path(), LAYOUT, |e| got.push(e)).unwrap();
        assert_eq!(got, (0..4).map(|i| entry(i, 2)).collect::<Vec<_>>());
        assert!(recovery.damage.unwrap().contains("torn entry"));
        assert_eq!(
            std::fs::read(&path).unwrap(),
            before,
            "nothing cut or written"
        );
    }

    #[test]
    fn a_flipped_byte_is_never_loaded_and_later_segments_are_set_aside() {
        let tmp = tempfile::tempdir().unwrap();
        let (mut log, _) = ReplayLog::open(tmp.path(), LAYOUT, |_| {}).unwrap();
        for i in 0..6 {
            append(&mut log, &entry(i, 3));
        }
        log.roll().unwrap();
        append(&mut log, &entry(6, 1));
        let path = segment_path(tmp.path(), 0);
        let mut bytes = std::fs::read(&path).unwrap();
        let third =
            HEADER_BYTES as usize + 2 * (ENTRY_HEAD + PAYLOAD_HEAD + 3 * 4 * LAYOUT.stride());
        bytes[third + ENTRY_HEAD + PAYLOAD_HEAD + 5] ^= 0x40;
        std::fs::write(&path, bytes).unwrap();
        let (got, recovery, position) = read_all(tmp.path());
        assert_eq!(got, (0..2).map(|i| entry(i, 3)).collect::<Vec<_>>());
        let damage = recovery.damage.unwrap();
        assert!(
            damage.contains("segment-000000.log") && damage.contains("checksum"),
            "{damage}"
        );
        assert_eq!((position.segment, position.entries), (0, 2));
        assert!(segment_path(tmp.path(), 1)
            .with_extension("log.after-damage")
            .is_file());
    }

    #[test]
    fn a_segment_of_another_layout_is_refused_and_kept() {
        let tmp = tempfile::tempdir().unwrap();
        let (mut log, _) = ReplayLog::open(tmp.path(), LAYOUT, |_| {}).unwrap();
        append(&mut log, &entry(0, 1));
        drop(log);
        let other = TransitionLayout {
            obs_dim: 3,
            act_dim: 1,
        };
        let Err(e) = ReplayLog::open(tmp.path(), other, |_| {}) else {
            panic!("a segment of another layout was opened");
        };
        assert!(e.to_string().contains("transition layout"), "{e}");
        // Nothing was cut: the run's own layout still reads the entry.
        assert_eq!(read_all(tmp.path()).0, [entry(0, 1)]);
    }

    #[test]
    fn segments_of_earlier_formats_are_read_as_such_and_continued_in_a_new_one() {
        for format in [Format::EnvBounds, Format::Untagged] {
            let tmp = tempfile::tempdir().unwrap();
            let first = segment_path(tmp.path(), 0);
            let old = entry(0, 2);
            let bytes = earlier_segment(LAYOUT, format, &[(old.head, &old.records)]);
            std::fs::write(&first, &bytes).unwrap();

            let (mut log, recovery) = ReplayLog::open(tmp.path(), LAYOUT, |_| {}).unwrap();
            assert_eq!(recovery.records, 2, "{format:?}");
            assert_eq!(
                log.position().segment,
                1,
                "{format:?}: a new segment for the new format"
            );
            append(&mut log, &entry(1, 1));
            drop(log);
            assert_eq!(
                std::fs::read(&first).unwrap(),
                bytes,
                "the old segment untouched"
            );
            let (got, recovery, _) = read_all(tmp.path());
            // Read back in the current layout, the flag 0: no cached policy acted then.
            let mut old = Entry {
                env_bounds: format == Format::EnvBounds,
                ..entry(0, 2)
            };
            for record in old.records.chunks_exact_mut(LAYOUT.stride()) {
                record[LAYOUT.cached()] = 0.0;
            }
            assert_eq!(got, [old, entry(1, 1)], "{format:?}");
            assert_eq!(recovery.damage, None);
        }
    }
}
