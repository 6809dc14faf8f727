//! Any byte stream, fed in any chunking, never panics the Protocol 2.0 decoder or the device-side request parser,
//! and every packet it yields re-encodes to a packet that decodes to the same thing.
#![no_main]

use libfuzzer_sys::fuzz_target;
use sorter::dynamixel::device::parse_request;
use sorter::dynamixel::{packet, Decoder};

fuzz_target!(|data: &[u8]| {
    // The first byte picks a chunk size, so splits at every position are explored.
    let Some((&split, stream)) = data.split_first() else { return };
    let chunk = usize::from(split % 32) + 1;
    let mut d = Decoder::new();
    for part in stream.chunks(chunk) {
        d.push(part);
        while let Some(item) = d.next_packet() {
            let Ok(p) = item else { continue };
            let _ = parse_request(&p);
            let mut again = Vec::new();
            packet::encode(&mut again, p.id, p.instruction, &p.params);
            let mut d2 = Decoder::new();
            d2.push(&again);
            let q = d2.next_packet().expect("a re-encoded packet decodes").expect("and is valid");
            assert_eq!((q.id, q.instruction, &q.params), (p.id, p.instruction, &p.params));
        }
    }
});
