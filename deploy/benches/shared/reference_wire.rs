//! What the transport benches (`deploy/benches/transport.rs`, `link/benches/link.rs`) share:
//! the frames their socket references send with bincode 2, and how they report.

/// A transitions sample as the socket reference sends it: the same header fields and records.
#[derive(bincode::Encode, bincode::Decode)]
pub(crate) struct Frame {
    pub(crate) actor: u32,
    pub(crate) count: u32,
    pub(crate) actor_env_steps: u64,
    pub(crate) records: Vec<f32>,
}

/// A parameter set as the socket reference sends it.
#[derive(bincode::Encode, bincode::Decode)]
pub(crate) struct ParamsFrame {
    pub(crate) version: u64,
    pub(crate) params: Vec<f32>,
}

pub(crate) fn cfg() -> bincode::config::Configuration {
    bincode::config::standard()
}

pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// One `BENCH` line; `ratio` > 1 means ours is better.
pub(crate) fn bench_line(
    name: &str,
    ours: f64,
    reference: f64,
    higher_is_better: bool,
    unit: &str,
) {
    let ratio = if higher_is_better {
        ours / reference
    } else {
        reference / ours
    };
    println!("BENCH {name} ours={ours:.4} ref={reference:.4} ratio={ratio:.2} unit={unit}");
}

/// The socket reference's parameter broadcast: `rounds + 1` rounds of `floats` floats written to
/// every stream at once (one writer thread each, as a socket broadcast would do it), each round
/// until every reader acknowledged it with the version's 8 bytes; the median round in ms, the
/// first left out as warm-up.
pub(crate) fn broadcast_rounds<S: Sync>(streams: &[S], floats: usize, rounds: u64) -> f64
where
    for<'a> &'a S: std::io::Read + std::io::Write,
{
    use std::io::{Read, Write};
    let params: Vec<f32> = (0..floats).map(|i| i as f32).collect();
    let mut times = Vec::new();
    for round in 1..=rounds + 1 {
        let start = std::time::Instant::now();
        std::thread::scope(|s| {
            for stream in streams {
                let params = &params;
                s.spawn(move || {
                    let mut w = std::io::BufWriter::with_capacity(1 << 20, stream);
                    let frame = ParamsFrame {
                        version: round,
                        params: params.clone(),
                    };
                    bincode::encode_into_std_write(&frame, &mut w, cfg()).unwrap();
                    w.flush().unwrap();
                    let mut ack = [0u8; 8];
                    (&*stream).read_exact(&mut ack).unwrap();
                });
            }
        });
        if round > 1 {
            times.push(start.elapsed().as_secs_f64() * 1e3);
        }
    }
    median(times)
}

/// The socket reference's reader: acknowledges every parameter set with its version.
pub(crate) fn broadcast_reader<S>(stream: &S)
where
    for<'a> &'a S: std::io::Read + std::io::Write,
{
    use std::io::Write;
    let mut reader = std::io::BufReader::with_capacity(1 << 20, stream);
    while let Ok(frame) = bincode::decode_from_std_read::<ParamsFrame, _, _>(&mut reader, cfg()) {
        if (&*stream).write_all(&frame.version.to_le_bytes()).is_err() {
            return;
        }
    }
}
