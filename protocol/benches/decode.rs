//! Decode throughput and per-frame cost for the hot path: SAMPLE frames.
//!
//! Run with `cargo bench -p compassd-protocol --bench decode`.

use std::hint::black_box;

use compassd_protocol::{encode, Decoder, Message, Sample, SampleStatus};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};

const FRAMES_IN_STREAM: usize = 1000;

fn sample(counter: u32) -> Message {
    Message::Sample(Sample {
        timestamp_us: counter.wrapping_mul(10_000),
        counter,
        accel_raw: [12, -34, 16_384],
        mag_set_raw: [1200, -800, 2100],
        mag_reset_raw: [-1100, 900, -1900],
        temperature_raw: 2345,
        status: SampleStatus::CALIBRATION_VALID,
    })
}

fn sample_stream() -> Vec<u8> {
    let mut out = Vec::new();
    for i in 0..FRAMES_IN_STREAM as u32 {
        if let Ok(frame) = encode(&sample(i), i as u16) {
            out.extend_from_slice(&frame);
        }
    }
    out
}

fn bench_decode(c: &mut Criterion) {
    let stream = sample_stream();
    let single = encode(&sample(1), 1).unwrap_or_default();

    let mut group = c.benchmark_group("decode");

    group.throughput(Throughput::Bytes(stream.len() as u64));
    group.bench_function("sample_stream_1000_frames_4k_chunks", |b| {
        let mut decoder = Decoder::new();
        b.iter(|| {
            let mut frames = 0usize;
            for chunk in stream.chunks(4096) {
                for item in decoder.feed(black_box(chunk)) {
                    frames += usize::from(item.is_ok());
                }
            }
            assert_eq!(frames, FRAMES_IN_STREAM);
        })
    });

    group.throughput(Throughput::Bytes(single.len() as u64));
    group.bench_function("one_sample_frame", |b| {
        let mut decoder = Decoder::new();
        b.iter(|| {
            let item = decoder.feed(black_box(&single)).next();
            black_box(item)
        })
    });

    group.finish();
}

criterion_group!(benches, bench_decode);
criterion_main!(benches);
