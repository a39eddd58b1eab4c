//! A run's metrics as TensorBoard event files (`runs/<id>/tb/events.out.tfevents.*`), so that
//! `tensorboard --logdir runs` shows every metrics.csv column as a scalar.
//!
//! Why our own writer: the Rust TensorBoard crates are unmaintained (the last, 2022, is marked
//! inactive by its author and pulls protobuf 2 and an old image stack). The format is small: a
//! file of TFRecord frames (length, masked CRC-32C of the length, an `Event` protobuf, masked
//! CRC-32C of the event), the first event naming the file version. prost encodes the messages
//! and crc32c computes the checksums.

use std::io::Write;
use std::path::{Path, PathBuf};

/// TensorBoard's `Event` message (tensorflow/core/util/event.proto), the fields we write.
#[derive(Clone, PartialEq, prost::Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(oneof = "EventWhat", tags = "3, 5")]
    what: Option<EventWhat>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum EventWhat {
    /// The first event of a file: "brain.Event:2".
    #[prost(string, tag = "3")]
    FileVersion(String),
    #[prost(message, tag = "5")]
    Summary(Summary),
}

/// `Summary` (tensorflow/core/framework/summary.proto).
#[derive(Clone, PartialEq, prost::Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

/// `Summary.Value`: a tag and a scalar. The scalar is the `simple_value` case of the message's
/// `value` oneof; declared as a oneof here too, so that 0.0 is written rather than omitted as
/// a proto3 default (a value with no case set is no scalar to TensorBoard).
#[derive(Clone, PartialEq, prost::Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(oneof = "ValueKind", tags = "2")]
    value: Option<ValueKind>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum ValueKind {
    #[prost(float, tag = "2")]
    SimpleValue(f32),
}

/// TFRecord's checksum: CRC-32C, rotated right by 15 bits and offset by a constant.
fn masked_crc(bytes: &[u8]) -> u32 {
    crc32c::crc32c(bytes)
        .rotate_right(15)
        .wrapping_add(0xa282_ead8)
}

/// One event file of a run, appended to as scalars arrive.
pub struct EventWriter {
    file: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
}

impl EventWriter {
    /// Starts a new event file in `dir` (created if missing). A resumed run starts another
    /// file beside the first: TensorBoard reads every event file of a directory as one series.
    pub fn create(dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(dir)
            .map_err(|e| anyhow::anyhow!("{}: cannot create: {e}", dir.display()))?;
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_string())
            .unwrap_or_else(|_| "localhost".into());
        // TensorBoard's own naming; the nanoseconds keep two files of one second apart.
        let path = dir.join(format!(
            "events.out.tfevents.{}.{host}.{}.{}",
            now.as_secs(),
            std::process::id(),
            now.subsec_nanos()
        ));
        let file = std::fs::OpenOptions::new()
            .create_new(true)
            .write(true)
            .open(&path)
            .map_err(|e| anyhow::anyhow!("{}: cannot create: {e}", path.display()))?;
        let mut writer = Self {
            file: std::io::BufWriter::new(file),
            path,
        };
        writer.append(&Event {
            wall_time: now.as_secs_f64(),
            step: 0,
            what: Some(EventWhat::FileVersion("brain.Event:2".into())),
        })?;
        writer.flush()?;
        Ok(writer)
    }

    /// The file written to.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one event holding `scalars` (tag, value) at `step`, stamped `wall_time` (Unix
    /// seconds). Nothing is written for an empty list.
    pub fn scalars(
        &mut self,
        wall_time: f64,
        step: u64,
        scalars: &[(String, f32)],
    ) -> std::io::Result<()> {
        if scalars.is_empty() {
            return Ok(());
        }
        let value = scalars
            .iter()
            .map(|(tag, v)| SummaryValue {
                tag: tag.clone(),
                value: Some(ValueKind::SimpleValue(*v)),
            })
            .collect();
        self.append(&Event {
            wall_time,
            step: i64::try_from(step).unwrap_or(i64::MAX),
            what: Some(EventWhat::Summary(Summary { value })),
        })
    }

    /// Pushes buffered events to the file.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }

    /// One TFRecord frame.
    fn append(&mut self, event: &Event) -> std::io::Result<()> {
        let data = prost::Message::encode_to_vec(event);
        let len = (data.len() as u64).to_le_bytes();
        self.file.write_all(&len)?;
        self.file.write_all(&masked_crc(&len).to_le_bytes())?;
        self.file.write_all(&data)?;
        self.file.write_all(&masked_crc(&data).to_le_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reads the frames of an event file back, checking both checksums of each.
    fn frames(bytes: &[u8]) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let len_bytes = &bytes[at..at + 8];
            let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
            let crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap());
            assert_eq!(crc, masked_crc(len_bytes));
            let data = &bytes[at + 12..at + 12 + len];
            let crc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
            assert_eq!(crc, masked_crc(data));
            out.push(data.to_vec());
            at += 16 + len;
        }
        out
    }

    #[test]
    fn the_checksum_is_castagnolis() {
        // CRC-32C's check value (RFC 3720): TFRecord's CRC, not zlib's CRC-32 (0xcbf43926).
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
    }

    #[test]
    fn events_round_trip_with_zero_values_kept() {
        let tmp = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(tmp.path()).unwrap();
        let scalars = vec![
            ("train/q_loss".to_string(), 0.0),
            ("eval/return".into(), -3.5),
        ];
        w.scalars(12.5, 4000, &scalars).unwrap();
        w.flush().unwrap();
        let frames = frames(&std::fs::read(w.path()).unwrap());
        assert_eq!(frames.len(), 2);
        let first: Event = prost::Message::decode(frames[0].as_slice()).unwrap();
        assert_eq!(
            first.what,
            Some(EventWhat::FileVersion("brain.Event:2".into()))
        );
        let second: Event = prost::Message::decode(frames[1].as_slice()).unwrap();
        assert_eq!((second.wall_time, second.step), (12.5, 4000));
        let Some(EventWhat::Summary(summary)) = second.what else {
            panic!("no summary: {second:?}");
        };
        let read: Vec<(String, Option<ValueKind>)> = summary
            .value
            .into_iter()
            .map(|v| (v.tag, v.value))
            .collect();
        assert_eq!(
            read,
            vec![
                ("train/q_loss".into(), Some(ValueKind::SimpleValue(0.0))),
                ("eval/return".into(), Some(ValueKind::SimpleValue(-3.5))),
            ]
        );
    }
}
