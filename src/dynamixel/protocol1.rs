//! Just enough Dynamixel Protocol 1.0 to recognise a servo left in it: the ping and its status. The controller
//! speaks 2.0 only; an XM430 can be switched to 1.0 (Protocol Type, address 13), and one that is hears nothing of
//! 2.0, so a scan in 2.0 alone would call it missing.
//!
//! A 1.0 packet is `FF FF ID LEN INSTR|ERROR PARAMS... CHECKSUM`, LEN counting what follows it, the checksum the
//! low byte of the inverted sum of ID, LEN and the rest. The ping of ID 1 is `FF FF 01 02 01 FB` and its status
//! without error `FF FF 01 02 00 FC`.

/// The 1.0 header (2.0's is `FF FF FD 00`).
pub const HEADER: [u8; 2] = [0xFF, 0xFF];
/// The ping instruction.
pub const PING: u8 = 0x01;
/// The broadcast ID (no servo answers a broadcast 1.0 ping).
pub const BROADCAST_ID: u8 = 0xFE;
/// A ping and its status are the same length: header, ID, LEN = 2, instruction or error, checksum.
pub const PING_LEN: usize = 6;

/// The checksum of the bytes from the ID to the last parameter.
pub fn checksum(body: &[u8]) -> u8 {
    !body.iter().fold(0u8, |sum, b| sum.wrapping_add(*b))
}

/// A six-byte packet: the header, `id`, LEN = 2, `byte` (an instruction or an error) and the checksum.
fn short(id: u8, byte: u8) -> [u8; PING_LEN] {
    [HEADER[0], HEADER[1], id, 2, byte, checksum(&[id, 2, byte])]
}

/// The ping of `id`.
pub fn ping(id: u8) -> [u8; PING_LEN] {
    short(id, PING)
}

/// The status a servo `id` sends back to a ping, with its error byte.
pub fn ping_status(id: u8, error: u8) -> [u8; PING_LEN] {
    short(id, error)
}

/// Every well-formed six-byte packet in `bytes` (header, LEN = 2, checksum right): its ID and its instruction or
/// error byte, in order.
pub fn short_packets(bytes: &[u8]) -> Vec<(u8, u8)> {
    let mut found = Vec::new();
    let mut i = 0;
    while i + PING_LEN <= bytes.len() {
        let p = &bytes[i..i + PING_LEN];
        if p[..2] == HEADER && p[2] <= BROADCAST_ID && p[3] == 2 && p[5] == checksum(&p[2..5]) {
            found.push((p[2], p[4]));
            i += PING_LEN;
        } else {
            i += 1;
        }
    }
    found
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_manuals_ping_and_status_byte_for_byte() {
        assert_eq!(ping(1), [0xFF, 0xFF, 0x01, 0x02, 0x01, 0xFB]);
        assert_eq!(ping_status(1, 0), [0xFF, 0xFF, 0x01, 0x02, 0x00, 0xFC]);
    }

    #[test]
    fn short_packets_are_found_among_noise_and_a_bad_checksum_is_not() {
        let mut line = vec![0x00, 0xFF];
        line.extend(ping_status(11, 0));
        line.extend([0xFF, 0xFF, 12, 2, 0, 0x00]); // checksum wrong
        line.extend(ping_status(13, 0x20));
        assert_eq!(short_packets(&line), vec![(11, 0), (13, 0x20)]);
        // A 2.0 ping (header FF FF FD 00) is not one.
        let mut v2 = Vec::new();
        crate::dynamixel::packet::ping(&mut v2, 1);
        assert!(short_packets(&v2).is_empty());
    }
}
