//! The codec's share of a control cycle: encode a 5-servo sync write + sync read, decode the five statuses; and
//! the CRC-16 of that cycle's packets by the codec's own table beside the `crc` crate's CRC-16/UMTS.

use crc::{Crc, Table, CRC_16_UMTS};
use criterion::{black_box, criterion_group, criterion_main, Criterion};
use sorter::dynamixel::{packet, Decoder};

/// The `crc` crate's CRC-16/UMTS: byte-wise table (its default) and slice-by-16.
const UMTS: Crc<u16> = Crc::<u16>::new(&CRC_16_UMTS);
const UMTS_16: Crc<u16, Table<16>> = Crc::<u16, Table<16>>::new(&CRC_16_UMTS);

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

    // What each CRC of one cycle covers: the sync write, the sync read and the five statuses, each without its CRC.
    let mut frames: Vec<Vec<u8>> = Vec::new();
    let mut one = |f: &dyn Fn(&mut Vec<u8>) -> usize| {
        let mut b = Vec::new();
        f(&mut b);
        b.truncate(b.len() - 2);
        frames.push(b);
    };
    one(&|b| packet::sync_write(b, 116, 4, ids.iter().map(|&id| (id, 2048i32.to_le_bytes()))));
    one(&|b| packet::sync_read(b, 132, 4, &ids));
    for &id in &ids {
        one(&|b| packet::status(b, id, 0, &2048u32.to_le_bytes()));
    }
    let sum = |crc: &dyn Fn(&[u8]) -> u16| frames.iter().map(|f| u32::from(crc(black_box(f)))).sum::<u32>();
    assert_eq!(sum(&packet::crc16), sum(&|f| UMTS.checksum(f)));
    c.bench_function("crc16_cycle_codec_table", |b| b.iter(|| sum(&packet::crc16)));
    c.bench_function("crc16_cycle_crc_crate", |b| b.iter(|| sum(&|f| UMTS.checksum(f))));
    c.bench_function("crc16_cycle_crc_crate_slice16", |b| b.iter(|| sum(&|f| UMTS_16.checksum(f))));
}

criterion_group!(dynamixel, benches);
criterion_main!(dynamixel);
