//! Modbus RTU frames, the part the EPick speaks: read input registers (function 4), write
//! multiple registers (function 16) and exception answers, each frame ending in the CRC-16
//! of the Modbus serial-line specification (polynomial 0xA001 reflected, initial 0xFFFF,
//! low byte first).
//!
//! RTU marks the end of a frame by 3.5 characters of silence, which a TCP byte stream does
//! not keep; a master therefore knows how long the answer to its request is
//! ([`Request::answer_len`], or [`EXCEPTION_LEN`] when the function byte has its high bit
//! set), and a slave knows a request's length from its first seven bytes
//! ([`request_len`]). Nothing here allocates: frames are written into the caller's buffer.
//!
//! Written by hand rather than on a Modbus crate: the gripper needs two functions; the
//! crates on crates.io either bring an async runtime (tokio-modbus) onto the robot bridge's
//! 500 Hz thread or leave the stream handling to the caller anyway (rmodbus), and the frame
//! code is short enough to check against the examples in Robotiq's manual (the tests).

use thiserror::Error;

/// Function code: read input registers.
pub const READ_INPUT_REGISTERS: u8 = 0x04;
/// Function code: write multiple registers.
pub const WRITE_MULTIPLE_REGISTERS: u8 = 0x10;
/// Length of an exception answer: slave, function | 0x80, code, CRC.
pub const EXCEPTION_LEN: usize = 5;
/// Most registers one request of this module reads or writes (the EPick has 8 of each).
pub const MAX_REGISTERS: usize = 8;
/// Longest frame this module writes or reads, bytes.
pub const MAX_FRAME: usize = 9 + 2 * MAX_REGISTERS + 2;

/// Modbus exception codes (the specification's names).
pub fn exception_name(code: u8) -> &'static str {
    match code {
        1 => "illegal function",
        2 => "illegal data address",
        3 => "illegal data value",
        4 => "slave device failure",
        5 => "acknowledge",
        6 => "slave device busy",
        _ => "unknown exception",
    }
}

/// What went wrong with a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum RtuError {
    /// The CRC at the end of the frame does not match its bytes.
    #[error("CRC {got:#06x} does not match the frame's {expected:#06x}")]
    Crc {
        /// CRC computed over the frame.
        expected: u16,
        /// CRC the frame carries.
        got: u16,
    },
    /// The answer came from another slave.
    #[error("answer from slave {got}, expected slave {expected}")]
    WrongSlave {
        /// The request's slave.
        expected: u8,
        /// The answer's.
        got: u8,
    },
    /// The answer is for another function.
    #[error("answer for function {got}, expected function {expected}")]
    WrongFunction {
        /// The request's function.
        expected: u8,
        /// The answer's.
        got: u8,
    },
    /// The slave refused the request.
    #[error("slave refused function {function}: exception {code} ({})", exception_name(*code))]
    Exception {
        /// The request's function.
        function: u8,
        /// The exception code.
        code: u8,
    },
    /// The frame's length or byte count is not what the function needs.
    #[error("frame of {got} bytes, expected {expected}")]
    Length {
        /// Bytes the function needs.
        expected: usize,
        /// Bytes there are.
        got: usize,
    },
    /// A write answer that echoes another address or count than was written.
    #[error("write answer echoes {got_count} registers at {got_address:#06x}, wrote {count} at {address:#06x}")]
    Echo {
        /// Written address.
        address: u16,
        /// Written count.
        count: u16,
        /// Echoed address.
        got_address: u16,
        /// Echoed count.
        got_count: u16,
    },
    /// A function this module does not serve.
    #[error("function {0} is not supported")]
    Unsupported(u8),
}

/// CRC-16/MODBUS of `bytes`.
pub fn crc16(bytes: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in bytes {
        crc ^= b as u16;
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xA001
            } else {
                crc >> 1
            };
        }
    }
    crc
}

/// Append the CRC of `frame[..len]` at `len`; the frame's new length.
fn seal(frame: &mut [u8], len: usize) -> usize {
    let crc = crc16(&frame[..len]);
    frame[len] = (crc & 0xFF) as u8;
    frame[len + 1] = (crc >> 8) as u8;
    len + 2
}

/// Check the CRC that ends `frame`.
fn check_crc(frame: &[u8]) -> Result<(), RtuError> {
    if frame.len() < 4 {
        return Err(RtuError::Length {
            expected: 4,
            got: frame.len(),
        });
    }
    let n = frame.len() - 2;
    let expected = crc16(&frame[..n]);
    let got = u16::from_le_bytes([frame[n], frame[n + 1]]);
    if expected != got {
        return Err(RtuError::Crc { expected, got });
    }
    Ok(())
}

fn be16(b: &[u8]) -> u16 {
    u16::from_be_bytes([b[0], b[1]])
}

/// A request from the master.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    /// Function 4: `count` input registers from `address`.
    ReadInputRegisters {
        /// First register.
        address: u16,
        /// Registers to read (1..=[`MAX_REGISTERS`]).
        count: u16,
    },
    /// Function 16: the first `count` of `values` to the registers from `address`.
    WriteMultipleRegisters {
        /// First register.
        address: u16,
        /// Registers to write (1..=[`MAX_REGISTERS`]).
        count: u16,
        /// The values; the first `count` are written.
        values: [u16; MAX_REGISTERS],
    },
}

impl Request {
    /// Function 16 of `values` (at most [`MAX_REGISTERS`]) from `address`.
    pub fn write(address: u16, values: &[u16]) -> Self {
        let count = values.len().min(MAX_REGISTERS);
        let mut v = [0; MAX_REGISTERS];
        v[..count].copy_from_slice(&values[..count]);
        Self::WriteMultipleRegisters {
            address,
            count: count as u16,
            values: v,
        }
    }

    /// The function code.
    pub fn function(&self) -> u8 {
        match self {
            Self::ReadInputRegisters { .. } => READ_INPUT_REGISTERS,
            Self::WriteMultipleRegisters { .. } => WRITE_MULTIPLE_REGISTERS,
        }
    }

    /// Write the frame for `slave` into `out`; its length.
    pub fn encode(&self, slave: u8, out: &mut [u8; MAX_FRAME]) -> usize {
        out[0] = slave;
        out[1] = self.function();
        match *self {
            Self::ReadInputRegisters { address, count } => {
                out[2..4].copy_from_slice(&address.to_be_bytes());
                out[4..6].copy_from_slice(&count.to_be_bytes());
                seal(out, 6)
            }
            Self::WriteMultipleRegisters {
                address,
                count,
                values,
            } => {
                out[2..4].copy_from_slice(&address.to_be_bytes());
                out[4..6].copy_from_slice(&count.to_be_bytes());
                out[6] = (2 * count) as u8;
                for (k, v) in values[..count as usize].iter().enumerate() {
                    out[7 + 2 * k..9 + 2 * k].copy_from_slice(&v.to_be_bytes());
                }
                seal(out, 7 + 2 * count as usize)
            }
        }
    }

    /// Length of the slave's normal answer, bytes.
    pub fn answer_len(&self) -> usize {
        match self {
            Self::ReadInputRegisters { count, .. } => 5 + 2 * *count as usize,
            Self::WriteMultipleRegisters { .. } => 8,
        }
    }

    /// Check `slave`'s answer `frame` to this request; a read's registers go to `regs`.
    pub fn decode_answer(&self, slave: u8, frame: &[u8], regs: &mut [u16]) -> Result<(), RtuError> {
        check_crc(frame)?;
        if frame[0] != slave {
            return Err(RtuError::WrongSlave {
                expected: slave,
                got: frame[0],
            });
        }
        let function = self.function();
        if frame[1] == function | 0x80 {
            return Err(RtuError::Exception {
                function,
                code: frame[2],
            });
        }
        if frame[1] != function {
            return Err(RtuError::WrongFunction {
                expected: function,
                got: frame[1],
            });
        }
        if frame.len() != self.answer_len() {
            return Err(RtuError::Length {
                expected: self.answer_len(),
                got: frame.len(),
            });
        }
        match *self {
            Self::ReadInputRegisters { count, .. } => {
                if frame[2] as usize != 2 * count as usize {
                    return Err(RtuError::Length {
                        expected: 2 * count as usize,
                        got: frame[2] as usize,
                    });
                }
                for (k, r) in regs.iter_mut().take(count as usize).enumerate() {
                    *r = be16(&frame[3 + 2 * k..]);
                }
                Ok(())
            }
            Self::WriteMultipleRegisters { address, count, .. } => {
                let (got_address, got_count) = (be16(&frame[2..]), be16(&frame[4..]));
                if (got_address, got_count) != (address, count) {
                    return Err(RtuError::Echo {
                        address,
                        count,
                        got_address,
                        got_count,
                    });
                }
                Ok(())
            }
        }
    }
}

/// The slave's side: how long the request starting with `prefix` is, once enough of it has
/// arrived (`None`: need more bytes). An unknown function is answered by its 8 bytes (the
/// shape of functions 1-6), so the slave can refuse it and stay in step.
pub fn request_len(prefix: &[u8]) -> Option<usize> {
    match *prefix.get(1)? {
        WRITE_MULTIPLE_REGISTERS => prefix.get(6).map(|n| 9 + *n as usize),
        _ => Some(8),
    }
}

/// The slave's side: the slave address and request in a whole `frame`.
pub fn decode_request(frame: &[u8]) -> Result<(u8, Request), RtuError> {
    check_crc(frame)?;
    let need = |n: usize| {
        if frame.len() == n {
            Ok(())
        } else {
            Err(RtuError::Length {
                expected: n,
                got: frame.len(),
            })
        }
    };
    let (slave, function) = (frame[0], frame[1]);
    match function {
        READ_INPUT_REGISTERS => {
            need(8)?;
            Ok((
                slave,
                Request::ReadInputRegisters {
                    address: be16(&frame[2..]),
                    count: be16(&frame[4..]),
                },
            ))
        }
        WRITE_MULTIPLE_REGISTERS => {
            if frame.len() < 9 {
                return Err(RtuError::Length {
                    expected: 9,
                    got: frame.len(),
                });
            }
            let count = be16(&frame[4..]);
            need(9 + 2 * count as usize)?;
            if frame[6] as usize != 2 * count as usize || count as usize > MAX_REGISTERS {
                return Err(RtuError::Length {
                    expected: 2 * count as usize,
                    got: frame[6] as usize,
                });
            }
            let mut values = [0; MAX_REGISTERS];
            for (k, v) in values.iter_mut().take(count as usize).enumerate() {
                *v = be16(&frame[7 + 2 * k..]);
            }
            Ok((
                slave,
                Request::WriteMultipleRegisters {
                    address: be16(&frame[2..]),
                    count,
                    values,
                },
            ))
        }
        f => Err(RtuError::Unsupported(f)),
    }
}

/// The slave's answer to a read: `regs` from `slave`.
pub fn encode_read_answer(slave: u8, regs: &[u16], out: &mut [u8; MAX_FRAME]) -> usize {
    out[0] = slave;
    out[1] = READ_INPUT_REGISTERS;
    out[2] = (2 * regs.len()) as u8;
    for (k, r) in regs.iter().enumerate() {
        out[3 + 2 * k..5 + 2 * k].copy_from_slice(&r.to_be_bytes());
    }
    seal(out, 3 + 2 * regs.len())
}

/// The slave's answer to a write: the echoed address and count.
pub fn encode_write_answer(
    slave: u8,
    address: u16,
    count: u16,
    out: &mut [u8; MAX_FRAME],
) -> usize {
    out[0] = slave;
    out[1] = WRITE_MULTIPLE_REGISTERS;
    out[2..4].copy_from_slice(&address.to_be_bytes());
    out[4..6].copy_from_slice(&count.to_be_bytes());
    seal(out, 6)
}

/// The slave's refusal of `function` with exception `code`.
pub fn encode_exception(slave: u8, function: u8, code: u8, out: &mut [u8; MAX_FRAME]) -> usize {
    out[0] = slave;
    out[1] = function | 0x80;
    out[2] = code;
    seal(out, 3)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(s: &str) -> Vec<u8> {
        s.split_whitespace()
            .map(|b| u8::from_str_radix(b, 16).unwrap())
            .collect()
    }

    /// The activation request and its answer as printed in Robotiq's gripper manuals
    /// (section 4.7, "Modbus RTU example"): CRC bytes included.
    #[test]
    fn frames_match_the_manuals_examples() {
        let mut out = [0; MAX_FRAME];
        let n = Request::write(0x03E8, &[0x0000, 0x0000, 0x0000]).encode(9, &mut out);
        assert_eq!(
            &out[..n],
            hex("09 10 03 E8 00 03 06 00 00 00 00 00 00 73 30")
        );
        let n = Request::write(0x03E8, &[0x0100, 0x0000, 0x0000]).encode(9, &mut out);
        assert_eq!(
            &out[..n],
            hex("09 10 03 E8 00 03 06 01 00 00 00 00 00 72 E1")
        );
        let n = encode_write_answer(9, 0x03E8, 3, &mut out);
        assert_eq!(&out[..n], hex("09 10 03 E8 00 03 01 30"));
        Request::write(0x03E8, &[0; 3])
            .decode_answer(9, &hex("09 10 03 E8 00 03 01 30"), &mut [])
            .unwrap();
    }

    #[test]
    fn a_request_round_trips_through_the_slave_side() {
        let mut out = [0; MAX_FRAME];
        for req in [
            Request::ReadInputRegisters {
                address: 0x07D0,
                count: 3,
            },
            Request::write(0x03E8, &[0x0B00, 0x0000, 0x1464]),
        ] {
            let n = req.encode(9, &mut out);
            assert_eq!(request_len(&out[..7]), Some(n));
            assert_eq!(decode_request(&out[..n]), Ok((9, req)));
        }
    }

    #[test]
    fn bad_answers_are_named() {
        let read = Request::ReadInputRegisters {
            address: 0x07D0,
            count: 3,
        };
        let mut out = [0; MAX_FRAME];
        let mut regs = [0u16; 3];
        let n = encode_read_answer(9, &[0x3100, 0x0000, 0x6400], &mut out);
        read.decode_answer(9, &out[..n], &mut regs).unwrap();
        assert_eq!(regs, [0x3100, 0x0000, 0x6400]);
        // One flipped bit: the CRC catches it.
        let mut bad = out[..n].to_vec();
        bad[4] ^= 0x10;
        assert!(matches!(
            read.decode_answer(9, &bad, &mut regs),
            Err(RtuError::Crc { .. })
        ));
        assert_eq!(
            read.decode_answer(7, &out[..n], &mut regs),
            Err(RtuError::WrongSlave {
                expected: 7,
                got: 9
            })
        );
        let n = encode_exception(9, READ_INPUT_REGISTERS, 2, &mut out);
        let e = read.decode_answer(9, &out[..n], &mut regs).unwrap_err();
        assert_eq!(
            e.to_string(),
            "slave refused function 4: exception 2 (illegal data address)"
        );
        let n = encode_write_answer(9, 0x03E9, 3, &mut out);
        assert!(matches!(
            Request::write(0x03E8, &[0; 3]).decode_answer(9, &out[..n], &mut []),
            Err(RtuError::Echo { .. })
        ));
    }
}
