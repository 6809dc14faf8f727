//! The codec against the e-manual's packets, stuffing round trips and decoder robustness.

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use sorter::dynamixel::packet::{self, Decoder, ErrorByte, ErrorCode, FactoryReset, FrameError, Packet};

fn hex(s: &str) -> Vec<u8> {
    s.split_whitespace().map(|b| u8::from_str_radix(b, 16).unwrap()).collect()
}

fn encoded(f: impl FnOnce(&mut Vec<u8>) -> usize) -> Vec<u8> {
    let mut buf = Vec::new();
    let n = f(&mut buf);
    assert_eq!(n, buf.len());
    buf
}

fn decode_one(bytes: &[u8]) -> Packet {
    let mut d = Decoder::new();
    d.push(bytes);
    let p = d.next().expect("a packet").expect("a valid packet");
    assert!(d.next().is_none());
    assert_eq!(d.pending(), 0);
    p
}

#[test]
fn crc_of_the_catalogue_check_string() {
    // CRC-16/UMTS (BUYPASS) check value over "123456789".
    assert_eq!(packet::crc16(b"123456789"), 0xFEE8);
    assert_eq!(packet::crc16(&hex("FF FF FD 00 01 03 00 01")), 0x4E19);
}

/// The `crc` crate's CRC-16/UMTS is the same CRC (poly 0x8005, init 0, not reflected): the check string and the
/// CRC of every e-manual packet below agree with the codec's (benches/dynamixel.rs compares their speed).
#[test]
fn the_crc_crates_umts_matches_the_emanual() {
    let umts = crc::Crc::<u16>::new(&crc::CRC_16_UMTS);
    assert_eq!(umts.checksum(b"123456789"), 0xFEE8);
    for p in [
        "FF FF FD 00 01 03 00 01 19 4E",
        "FF FF FD 00 01 07 00 02 84 00 04 00 1D 15",
        "FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89",
        "FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA",
        "FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87",
        "FF FF FD 00 FE 0D 00 92 01 90 00 02 00 02 92 00 01 00 1A 05",
        "FF FF FD 00 01 03 00 08 2F 4E",
    ] {
        let bytes = hex(p);
        let (body, crc) = bytes.split_at(bytes.len() - 2);
        assert_eq!(umts.checksum(body).to_le_bytes(), crc, "{p}");
        assert_eq!(packet::crc16(body), umts.checksum(body), "{p}");
    }
}

#[test]
fn emanual_instruction_packets_encode_byte_for_byte() {
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (encoded(|b| packet::ping(b, 1)), "FF FF FD 00 01 03 00 01 19 4E"),
        (encoded(|b| packet::read(b, 1, 132, 4)), "FF FF FD 00 01 07 00 02 84 00 04 00 1D 15"),
        (
            encoded(|b| packet::write(b, 1, 116, &512u32.to_le_bytes())),
            "FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89",
        ),
        (encoded(|b| packet::sync_read(b, 132, 4, &[1, 2])), "FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA"),
        (
            encoded(|b| packet::sync_write(b, 116, 4, [(1, 150u32.to_le_bytes()), (2, 170u32.to_le_bytes())])),
            "FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87",
        ),
        (
            encoded(|b| packet::bulk_read(b, &[(1, 144, 2), (2, 146, 1)])),
            "FF FF FD 00 FE 0D 00 92 01 90 00 02 00 02 92 00 01 00 1A 05",
        ),
        (encoded(|b| packet::reboot(b, 1)), "FF FF FD 00 01 03 00 08 2F 4E"),
    ];
    for (got, want) in cases {
        assert_eq!(got, hex(want), "encoding of {want}");
        let p = decode_one(&got);
        let want = hex(want);
        assert_eq!(p.id, want[4]);
        assert_eq!(p.instruction, want[7]);
        assert_eq!(p.params, want[8..want.len() - 2]);
    }
}

#[test]
fn emanual_status_packets_encode_and_decode() {
    let cases: [(u8, &[u8], &str); 4] = [
        (1, &[0x06, 0x04, 0x26], "FF FF FD 00 01 07 00 55 00 06 04 26 65 5D"),
        (1, &[0xA6, 0, 0, 0], "FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0"),
        (1, &[], "FF FF FD 00 01 04 00 55 00 A1 0C"),
        (2, &[0x1F, 0x08, 0, 0], "FF FF FD 00 02 08 00 55 00 1F 08 00 00 BA BE"),
    ];
    for (id, data, want) in cases {
        assert_eq!(encoded(|b| packet::status(b, id, 0, data)), hex(want));
        let p = decode_one(&hex(want));
        let s = p.status().expect("a status");
        assert_eq!((s.id, s.error, s.params), (id, ErrorByte(0), data));
    }
    // Ping's status: model 1030 (XM430-W210), firmware 38; read value 166; sync read value 2079.
    let p = decode_one(&hex("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D"));
    let s = p.status().unwrap();
    assert_eq!(u16::from_le_bytes([s.params[0], s.params[1]]), 1030);
    assert_eq!(s.params[2], 38);
    let p = decode_one(&hex("FF FF FD 00 02 08 00 55 00 1F 08 00 00 BA BE"));
    assert_eq!(u32::from_le_bytes(p.status().unwrap().params.try_into().unwrap()), 2079);
}

#[test]
fn other_instructions_have_the_documented_shape() {
    let fr = encoded(|b| packet::factory_reset(b, 1, FactoryReset::KeepIdAndBaud));
    assert_eq!(&fr[..9], &hex("FF FF FD 00 01 04 00 06 02")[..]);
    let p = decode_one(&fr);
    assert_eq!((p.instruction, p.params.as_slice()), (0x06, &[0x02][..]));
    let clear = decode_one(&encoded(|b| packet::clear_multi_turn(b, 1)));
    assert_eq!(clear.params, [0x01, 0x44, 0x58, 0x4C, 0x22]);
    let rw = decode_one(&encoded(|b| packet::reg_write(b, 3, 116, &[1, 2, 3, 4])));
    assert_eq!((rw.instruction, rw.params.as_slice()), (0x04, &[116, 0, 1, 2, 3, 4][..]));
    assert_eq!(decode_one(&encoded(|b| packet::action(b, 0xFE))).instruction, 0x05);
    let bw = decode_one(&encoded(|b| packet::bulk_write(b, &[(1, 116, &[1, 0, 0, 0][..]), (2, 65, &[1][..])])));
    assert_eq!(bw.params, [1, 116, 0, 4, 0, 1, 0, 0, 0, 2, 65, 0, 1, 0, 1]);
}

#[test]
fn error_byte_decodes_alert_and_codes() {
    let codes = [
        (1, ErrorCode::ResultFail),
        (2, ErrorCode::Instruction),
        (3, ErrorCode::Crc),
        (4, ErrorCode::DataRange),
        (5, ErrorCode::DataLength),
        (6, ErrorCode::DataLimit),
        (7, ErrorCode::Access),
    ];
    for (bits, code) in codes {
        assert_eq!(ErrorByte(bits).code(), Some(code));
        assert!(!ErrorByte(bits).alert());
        assert_eq!(ErrorByte(0x80 | bits).code(), Some(code));
        assert!(ErrorByte(0x80 | bits).alert());
        assert_eq!(code.bits(), bits);
    }
    assert_eq!(ErrorByte(0x80).code(), None);
    assert!(ErrorByte(0x80).alert());
    assert_eq!(ErrorByte(0).to_string(), "ok");
    assert!(ErrorByte(0x86).to_string().starts_with("data limit error"));
    assert!(ErrorByte(0x86).to_string().contains("alert"));
}

#[test]
fn stuffing_a_header_in_the_data_is_counted_and_checksummed() {
    // Writing FF FF FD 00 at 116 puts a header inside the parameters.
    let data = [0xFF, 0xFF, 0xFD, 0x00];
    let bytes = encoded(|b| packet::write(b, 1, 116, &data));
    // INST + addr(2) + 4 data + 1 stuffed FD = 8, + CRC 2 = 10.
    assert_eq!(u16::from_le_bytes([bytes[5], bytes[6]]), 10);
    assert_eq!(&bytes[7..15], &[0x03, 116, 0, 0xFF, 0xFF, 0xFD, 0xFD, 0x00]);
    let n = bytes.len();
    assert_eq!(packet::crc16(&bytes[..n - 2]).to_le_bytes(), [bytes[n - 2], bytes[n - 1]]);
    let p = decode_one(&bytes);
    assert_eq!(p.params, [116, 0, 0xFF, 0xFF, 0xFD, 0x00]);
}

#[test]
fn stuffing_round_trips_random_payloads() {
    let mut rng = SmallRng::seed_from_u64(1);
    let mut with_header = 0;
    for _ in 0..20_000 {
        let n = rng.gen_range(0..64);
        // Bytes drawn mostly from FF/FD so header runs are common.
        let body: Vec<u8> = (0..n).map(|_| [0xFF, 0xFD, 0x00, rng.gen()][rng.gen_range(0..4)]).collect();
        let mut stuffed = Vec::new();
        packet::stuff_into(&mut stuffed, &body);
        let runs = body.windows(3).filter(|w| *w == [0xFF, 0xFF, 0xFD]).count();
        with_header += usize::from(runs > 0);
        assert_eq!(stuffed.len(), body.len() + runs);
        assert!(!stuffed.windows(4).any(|w| w == packet::HEADER), "header survived stuffing: {body:02X?}");
        let mut back = Vec::new();
        assert!(packet::unstuff_into(&mut back, &stuffed));
        assert_eq!(back, body);
        // Through a whole packet, with the LEN field counting the stuffed bytes.
        let bytes = encoded(|b| packet::encode(b, 7, 0x03, &body));
        assert_eq!(usize::from(u16::from_le_bytes([bytes[5], bytes[6]])), 1 + stuffed.len() + 2);
        assert_eq!(decode_one(&bytes).params, body);
    }
    assert!(with_header > 1000);
}

fn stream_of_three() -> (Vec<u8>, Vec<Packet>) {
    let mut bytes = Vec::new();
    packet::status(&mut bytes, 11, 0, &[1, 2, 3, 4]);
    packet::write(&mut bytes, 12, 116, &[0xFF, 0xFF, 0xFD, 0x00]);
    packet::ping(&mut bytes, 13);
    let mut d = Decoder::new();
    d.push(&bytes);
    let pkts: Vec<Packet> = d.map(Result::unwrap).collect();
    assert_eq!(pkts.len(), 3);
    (bytes, pkts)
}

#[test]
fn decoder_skips_garbage_before_the_header() {
    let (bytes, pkts) = stream_of_three();
    let mut d = Decoder::new();
    d.push(&[0x00, 0xFF, 0x12, 0xFF, 0xFF, 0xFD, 0x01, 0xFF, 0xFF]);
    assert!(d.next().is_none());
    d.push(&bytes);
    let got: Vec<Packet> = d.by_ref().map(Result::unwrap).collect();
    assert_eq!(got, pkts);
    assert_eq!(d.skipped(), 9);
}

#[test]
fn decoder_copes_with_a_split_at_every_position() {
    let (bytes, pkts) = stream_of_three();
    for cut in 0..=bytes.len() {
        let mut d = Decoder::new();
        d.push(&bytes[..cut]);
        let mut got: Vec<Packet> = d.by_ref().map(Result::unwrap).collect();
        d.push(&bytes[cut..]);
        got.extend(d.by_ref().map(Result::unwrap));
        assert_eq!(got, pkts, "split at {cut}");
    }
    // And byte by byte.
    let mut d = Decoder::new();
    let mut got = Vec::new();
    for b in &bytes {
        d.push(std::slice::from_ref(b));
        got.extend(d.by_ref().map(Result::unwrap));
    }
    assert_eq!(got, pkts);
}

#[test]
fn decoder_rejects_bad_crc_and_resyncs() {
    let (bytes, pkts) = stream_of_three();
    let mut bad = bytes.clone();
    bad[9] ^= 0x01; // a data byte of the first packet
    let mut d = Decoder::new();
    d.push(&bad);
    let items: Vec<Result<Packet, FrameError>> = d.collect();
    assert!(matches!(items[0], Err(FrameError::Crc { id: 11, .. })), "{items:?}");
    let good: Vec<Packet> = items.into_iter().filter_map(Result::ok).collect();
    assert_eq!(good, pkts[1..]);
}

#[test]
fn decoder_rejects_impossible_lengths_and_resyncs() {
    let (bytes, pkts) = stream_of_three();
    for len in [[0x02, 0x00], [0xFF, 0xFF], [0x01, 0x10]] {
        let mut stream = vec![0xFF, 0xFF, 0xFD, 0x00, 0x05, len[0], len[1]];
        stream.extend_from_slice(&bytes);
        let mut d = Decoder::new();
        d.push(&stream);
        let items: Vec<_> = d.collect();
        assert!(matches!(items[0], Err(FrameError::Length { id: 5, .. })), "{items:?}");
        assert_eq!(items.into_iter().filter_map(Result::ok).collect::<Vec<_>>(), pkts);
    }
}

#[test]
fn decoder_survives_random_streams() {
    let mut rng = SmallRng::seed_from_u64(42);
    let (valid, _) = stream_of_three();
    let mut d = Decoder::new();
    let mut packets = 0usize;
    for i in 0..150_000 {
        let n = rng.gen_range(0..40);
        let mut chunk: Vec<u8> = (0..n).map(|_| [0xFF, 0xFD, 0x00, rng.gen()][rng.gen_range(0..4)]).collect();
        if i % 100 == 0 {
            chunk.extend_from_slice(&valid);
        }
        d.push(&chunk);
        packets += d.by_ref().filter(Result::is_ok).count();
        assert!(d.pending() <= packet::MAX_LEN + packet::PREFIX_LEN + 40);
    }
    // Most embedded valid packets come through despite the noise around them.
    assert!(packets > 1000, "{packets}");
}

#[test]
fn a_five_servo_cycle_round_trips_through_the_decoder() {
    let ids = [11, 12, 13, 14, 15];
    let mut tx = Vec::with_capacity(256);
    let mut rx = Vec::with_capacity(256);
    let mut d = Decoder::new();
    for c in 0..2_000 {
        tx.clear();
        packet::sync_write(&mut tx, 116, 4, ids.iter().map(|&id| (id, (2048 + c % 100 + i32::from(id)).to_le_bytes())));
        packet::sync_read(&mut tx, 132, 4, &ids);
        d.push(&tx);
        rx.clear();
        for &id in &ids {
            packet::status(&mut rx, id, 0, &(c as u32).to_le_bytes());
        }
        d.push(&rx);
        let packets: Vec<_> = d.by_ref().map(Result::unwrap).collect();
        assert_eq!(packets.len(), 7);
        let statuses: Vec<_> = packets.iter().filter_map(|p| p.status()).collect();
        assert_eq!(statuses.iter().map(|s| s.id).collect::<Vec<_>>(), ids);
        assert!(statuses.iter().all(|s| s.params == (c as u32).to_le_bytes()));
    }
}

#[test]
fn stuffing_spans_the_instruction_byte() {
    // Found by the fuzzer: an FF instruction followed by FF FD is an FF FF FD run, stuffed on the way out and so
    // unstuffed on the way in.
    let mut buf = Vec::new();
    packet::encode(&mut buf, 1, 0xFF, &[0xFF, 0xFD, 0xFD, 0x00]);
    assert_eq!(&buf[7..12], &[0xFF, 0xFF, 0xFD, 0xFD, 0xFD]);
    let mut d = Decoder::new();
    d.push(&buf);
    let p = d.next_packet().unwrap().unwrap();
    assert_eq!((p.instruction, p.params.as_slice()), (0xFF, &[0xFF, 0xFD, 0xFD, 0x00][..]));
}

#[test]
fn an_unstuffed_header_pattern_in_a_body_is_a_framing_error() {
    // Found by the fuzzer: FF FF FD followed by anything but FD cannot come from a sender; such a body would
    // re-encode longer. A packet with a valid CRC around it is still refused, and the decoder resyncs after it.
    let body = [0x03, 0xFF, 0xFF, 0xFD, 0x01];
    let mut raw = vec![0xFF, 0xFF, 0xFD, 0x00, 0x07, (body.len() + 2) as u8, 0x00];
    raw.extend_from_slice(&body);
    let crc = packet::crc16(&raw);
    raw.extend_from_slice(&crc.to_le_bytes());
    let mut good = Vec::new();
    packet::ping(&mut good, 9);
    raw.extend_from_slice(&good);
    let mut d = Decoder::new();
    d.push(&raw);
    let items: Vec<_> = d.by_ref().collect();
    assert!(matches!(items[0], Err(FrameError::Stuffing { id: 7 })), "{items:?}");
    assert_eq!(items.last().unwrap().as_ref().unwrap().id, 9);
}
