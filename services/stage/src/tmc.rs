//! The TMC2209's single-wire UART (datasheet section 4): enough of it to read the microstep
//! counter (`MSCNT`) that stepper-phase homing needs. Pure: the bytes in and out; `rpi.rs`
//! moves them over the Pi's serial port.
//!
//! A read request is sync `0x05`, the driver's address (MS1/MS2: 0..=3), the register and a
//! CRC-8; the reply is sync, `0xFF`, the register, four data bytes (most significant first)
//! and a CRC-8. TX and RX share one wire through 1 kOhm, so the request comes back as an echo
//! before the reply.

/// MSCNT: the position in the four-full-step current table, 0..1023 in 1/256 microsteps.
pub const MSCNT: u8 = 0x6A;
const SYNC: u8 = 0x05;
const MASTER: u8 = 0xFF;

/// The datasheet's CRC-8 (polynomial x^8 + x^2 + x + 1, each byte taken least significant
/// bit first).
pub fn crc8(bytes: &[u8]) -> u8 {
    let mut crc = 0u8;
    for &byte in bytes {
        let mut b = byte;
        for _ in 0..8 {
            crc = if (crc >> 7) ^ (b & 1) != 0 { (crc << 1) ^ 0x07 } else { crc << 1 };
            b >>= 1;
        }
    }
    crc
}

pub fn read_request(address: u8, register: u8) -> [u8; 4] {
    let head = [SYNC, address, register & 0x7F];
    [head[0], head[1], head[2], crc8(&head)]
}

/// The register's value from what the wire returned after `request`: the echo of the request,
/// then the 8-byte reply.
pub fn parse_reply(request: &[u8; 4], wire: &[u8]) -> Result<u32, String> {
    if wire.len() != 12 {
        return Err(format!("{} bytes back, expected the 4-byte echo and an 8-byte reply (is PDN_UART wired to both TX and RX through 1 kOhm?)", wire.len()));
    }
    if wire[..4] != request[..] {
        return Err(format!("echo {:02X?} is not the request {request:02X?}", &wire[..4]));
    }
    let reply = &wire[4..];
    if reply[0] & 0x0F != SYNC || reply[1] != MASTER || reply[2] != request[2] {
        return Err(format!("not a reply to register {:#04x}: {reply:02X?}", request[2]));
    }
    if crc8(&reply[..7]) != reply[7] {
        return Err(format!("reply {reply:02X?} fails its CRC"));
    }
    Ok(u32::from_be_bytes([reply[3], reply[4], reply[5], reply[6]]))
}

/// The driver's phase in [0, 4 x microsteps) from MSCNT (256 / microsteps counts a step).
pub fn phase_of_mscnt(mscnt: u32, microsteps: u32) -> u32 {
    let per_step = (256 / microsteps.clamp(1, 256)) as f64;
    ((mscnt & 0x3FF) as f64 / per_step).round() as u32 % (4 * microsteps.clamp(1, 256))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values from an independent implementation of the datasheet's routine.
    #[test]
    fn the_crc_is_the_datasheets() {
        assert_eq!(crc8(&[0x05, 0x00, 0x6A]), 0xED);
        assert_eq!(crc8(&[0x05, 0xFF, 0x6A, 0x00, 0x00, 0x01, 0x50]), 0xB5);
        assert_eq!(read_request(0, MSCNT), [0x05, 0x00, 0x6A, 0xED]);
    }

    #[test]
    fn a_reply_is_read_and_a_damaged_one_refused() {
        let request = read_request(3, MSCNT);
        let mut reply = vec![0x05, 0xFF, 0x6A, 0x00, 0x00, 0x01, 0x50];
        reply.push(crc8(&reply));
        let wire: Vec<u8> = request.iter().chain(&reply).copied().collect();
        assert_eq!(parse_reply(&request, &wire), Ok(0x150));
        let mut bad = wire.clone();
        bad[9] ^= 1;
        assert!(parse_reply(&request, &bad).unwrap_err().contains("CRC"));
        assert!(parse_reply(&request, &wire[..8]).unwrap_err().contains("8 bytes back"));
        let mut other = wire;
        other[6] = 0x6B;
        assert!(parse_reply(&request, &other).is_err());
    }

    #[test]
    fn mscnt_counts_the_phase_in_steps_of_the_resolution() {
        // 16 microsteps: 16 counts a step, 64 phases a cycle.
        assert_eq!(phase_of_mscnt(0, 16), 0);
        assert_eq!(phase_of_mscnt(16 * 52, 16), 52);
        assert_eq!(phase_of_mscnt(1023, 16), 0);
        assert_eq!(phase_of_mscnt(8 * 3, 32), 3);
    }
}
