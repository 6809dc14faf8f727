//! The codec's share of a control cycle: encode a 5-servo sync write + sync read, decode the five statuses.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use sorter::dynamixel::{packet, Decoder};

fn benches(c: &mut Criterion) {
    let ids = [11u8, 12, 13, 14, 15];
    let mut tx = Vec::with_capacity(256);
    let mut rx = Vec::with_capacity(256);
    for &id in &ids {
        packet::status(&mut rx, id, 0, &2048u32.to_le_bytes());
    }
    let mut d = Decoder::new();
    c.bench_function("codec_cycle_5_servos", |b| {
        b.iter(|| {
            tx.clear();
            packet::sync_write(&mut tx, 116, 4, ids.iter().map(|&id| (id, (2048 + i32::from(id)).to_le_bytes())));
            packet::sync_read(&mut tx, 132, 4, &ids);
            d.push(black_box(&rx));
            black_box(d.by_ref().filter(Result::is_ok).count())
        })
    });
}

criterion_group!(dynamixel, benches);
criterion_main!(dynamixel);
