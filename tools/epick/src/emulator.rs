//! An EPick, emulated: a Modbus RTU slave (address 9) on a TCP port, as the UR tool
//! connector's RS485 socket presents a real one, with a vacuum model.
//!
//! The model: activation takes [`EmulatorConfig::activation_s`]; while gripping, the cup
//! seals once the push presses it on the object with at least `seal_force_n` (read from
//! `cup_force_n`, which the arm emulator writes) and the pressure then falls toward the
//! request with time constant `tau_s`; without a seal it stays near atmosphere and the grip
//! times out after rSP (gOBJ 3). gOBJ follows the pressure against rFR and rPR as the
//! manual describes; a seal, once made, holds until a release or an injected drop.
//! Faults on demand: the object drops, a major fault code, answers stall, the connection
//! drops.

use crate::registers::{
    Actuator, EpickRequest, EpickStatus, Fault, Mode, ObjectDetection, ACTION_ADDRESS,
    ATMOSPHERE_KPA, REGISTERS, SLAVE, STATUS_ADDRESS,
};
use crate::rtu::{
    decode_request, encode_exception, encode_read_answer, encode_write_answer, request_len,
    Request, RtuError, MAX_FRAME, MAX_REGISTERS,
};
use serde::Serialize;
use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The emulated gripper's physics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmulatorConfig {
    /// rACT 0 -> 1 to operational, s.
    pub activation_s: f64,
    /// Push force on the cup that makes the seal, N (the seal's F(S); FACTS.md: 7-22 N).
    pub seal_force_n: f64,
    /// Time constant of the pressure, s.
    pub tau_s: f64,
    /// Vacuum the generator reaches with the cup open (no seal), kPa.
    pub open_vacuum_kpa: f64,
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        Self {
            activation_s: 0.2,
            seal_force_n: 8.0,
            tau_s: 0.05,
            open_vacuum_kpa: 2.0,
        }
    }
}

/// Faults to inject.
#[derive(Debug, Default)]
pub struct Faults {
    /// The held object drops (the seal is lost).
    pub drop_object: AtomicBool,
    /// Report this gFLT code (0: none); 8 and above stop the vacuum generator.
    pub fault_code: AtomicU8,
    /// Answer nothing for this many milliseconds.
    pub stall_ms: AtomicU64,
    /// Close the connection now.
    pub drop_connection: AtomicBool,
}

/// The emulator's tally.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct EmulatorStats {
    /// Connections accepted.
    pub connections: u64,
    /// Requests answered.
    pub answered: u64,
    /// Frames dropped for a bad CRC or shape (a slave answers none).
    pub bad_frames: u64,
    /// Exceptions sent.
    pub exceptions: u64,
    /// Seals made.
    pub seals: u64,
    /// The latest status.
    pub status: Option<[u16; REGISTERS]>,
}

/// A running emulator; dropped: stopped.
pub struct EpickEmulator {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    faults: Arc<Faults>,
    stats: Arc<Mutex<EmulatorStats>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl EpickEmulator {
    /// Listen on `bind`; the push force on the cup is read from `cup_force_n` (f64 bits).
    pub fn start(
        bind: &str,
        cfg: EmulatorConfig,
        cup_force_n: Arc<AtomicU64>,
    ) -> std::io::Result<Self> {
        let listener = TcpListener::bind(bind)?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let faults = Arc::new(Faults::default());
        let stats = Arc::new(Mutex::new(EmulatorStats::default()));
        let (s, f, st) = (Arc::clone(&stop), Arc::clone(&faults), Arc::clone(&stats));
        let thread = std::thread::Builder::new()
            .name("dynamo-epick-emulator".into())
            .spawn(move || serve(listener, cfg, &cup_force_n, &s, &f, &st))?;
        Ok(Self {
            addr,
            stop,
            faults,
            stats,
            thread: Some(thread),
        })
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The fault switches.
    pub fn faults(&self) -> &Faults {
        &self.faults
    }

    /// Its tally so far.
    pub fn stats(&self) -> EmulatorStats {
        *self.stats.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl Drop for EpickEmulator {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The gripper's state, kept across connections as a real gripper's is.
struct Gripper {
    cfg: EmulatorConfig,
    request: EpickRequest,
    /// When rACT last went 0 -> 1.
    activated_at: Option<Instant>,
    /// When the current grip request began.
    grip_since: Option<Instant>,
    pressure_kpa: f64,
    sealed: bool,
    held: bool,
    object: ObjectDetection,
}

impl Gripper {
    fn new(cfg: EmulatorConfig) -> Self {
        Self {
            cfg,
            request: EpickRequest::RESET,
            activated_at: None,
            grip_since: None,
            pressure_kpa: ATMOSPHERE_KPA as f64,
            sealed: false,
            held: false,
            object: ObjectDetection::Regulating,
        }
    }

    fn write(&mut self, r: EpickRequest) {
        if r.activate && !self.request.activate {
            self.activated_at = Some(Instant::now());
        }
        if !r.activate {
            self.activated_at = None;
        }
        let grip = |q: &EpickRequest| q.regulate && q.pressure_request_kpa < ATMOSPHERE_KPA;
        if grip(&r) && !grip(&self.request) {
            self.grip_since = Some(Instant::now());
            self.object = ObjectDetection::Regulating;
            self.held = false;
        }
        if !grip(&r) {
            self.grip_since = None;
            self.sealed = false;
        }
        self.request = r;
    }

    fn operational(&self) -> bool {
        self.activated_at
            .is_some_and(|t| t.elapsed().as_secs_f64() >= self.cfg.activation_s)
    }

    /// Advance the model by `dt_s` with `force_n` on the cup.
    fn step(&mut self, dt_s: f64, force_n: f64, faults: &Faults) {
        let r = self.request;
        let major = faults.fault_code.load(Ordering::Relaxed) >= 8;
        let atmosphere = ATMOSPHERE_KPA as f64;
        let target = if !self.operational() || !r.regulate || major {
            self.sealed = false;
            atmosphere
        } else if r.pressure_request_kpa < ATMOSPHERE_KPA {
            if faults.drop_object.swap(false, Ordering::Relaxed) {
                self.sealed = false;
            } else if !self.sealed && !self.held && force_n >= self.cfg.seal_force_n {
                self.sealed = true;
            }
            if self.sealed {
                r.pressure_request_kpa as f64
            } else {
                atmosphere - self.cfg.open_vacuum_kpa
            }
        } else {
            r.pressure_request_kpa as f64
        };
        self.pressure_kpa += (target - self.pressure_kpa) * (dt_s / self.cfg.tau_s).min(1.0);
        if let Some(since) = self.grip_since.filter(|_| self.operational() && !major) {
            let p = self.pressure_kpa;
            self.object = if p <= r.pressure_request_kpa as f64 + 1.0 {
                ObjectDetection::DetectedAtMaxVacuum
            } else if p <= r.min_pressure_kpa as f64 {
                ObjectDetection::DetectedAtMinVacuum
            } else if self.held
                || (r.timeout_100ms > 0
                    && since.elapsed().as_secs_f64() > r.timeout_100ms as f64 / 10.0)
            {
                ObjectDetection::NoObject
            } else {
                ObjectDetection::Regulating
            };
            self.held |= self.object.holds();
        }
    }

    fn status(&self, faults: &Faults) -> EpickStatus {
        let r = self.request;
        let code = faults.fault_code.load(Ordering::Relaxed);
        let fault = if code != 0 {
            code
        } else if r.regulate && !r.activate {
            0x07 // activation bit not set
        } else {
            0
        };
        EpickStatus {
            activated: r.activate,
            mode: r.mode,
            regulating: r.regulate,
            activation_status: if self.operational() { 3 } else { 0 },
            object: if self.grip_since.is_some() {
                self.object
            } else {
                ObjectDetection::Regulating
            },
            actuator: if !self.operational() || !r.regulate {
                Actuator::Standby
            } else if r.pressure_request_kpa < ATMOSPHERE_KPA {
                Actuator::Gripping
            } else if r.pressure_request_kpa == ATMOSPHERE_KPA {
                Actuator::PassiveReleasing
            } else {
                Actuator::ActiveReleasing
            },
            fault: Fault(fault),
            pressure_request_kpa: r.pressure_request_kpa,
            pressure_kpa: self.pressure_kpa.round().clamp(0.0, 255.0) as u8,
        }
    }
}

fn serve(
    listener: TcpListener,
    cfg: EmulatorConfig,
    cup_force_n: &AtomicU64,
    stop: &AtomicBool,
    faults: &Faults,
    stats: &Mutex<EmulatorStats>,
) {
    let mut g = Gripper::new(cfg);
    let mut client: Option<(TcpStream, Vec<u8>)> = None;
    let mut last = Instant::now();
    let lock = || stats.lock().unwrap_or_else(|e| e.into_inner());
    while !stop.load(Ordering::Relaxed) {
        if let Ok((s, _)) = listener.accept() {
            let _ = s.set_nonblocking(true);
            let _ = s.set_nodelay(true);
            client = Some((s, Vec::with_capacity(256)));
            lock().connections += 1;
        }
        let now = Instant::now();
        let was_sealed = g.sealed;
        g.step(
            (now - last).as_secs_f64(),
            f64::from_bits(cup_force_n.load(Ordering::Relaxed)),
            faults,
        );
        last = now;
        {
            let mut s = lock();
            s.status = Some(g.status(faults).to_registers());
            s.seals += (g.sealed && !was_sealed) as u64;
        }
        if faults.drop_connection.swap(false, Ordering::Relaxed) {
            client = None;
        }
        let stall = faults.stall_ms.swap(0, Ordering::Relaxed);
        if stall > 0 {
            std::thread::sleep(Duration::from_millis(stall));
        }
        if let Some((stream, buf)) = client.as_mut() {
            if !matches!(answer(stream, buf, &mut g, faults, stats), Ok(true)) {
                client = None;
            }
        }
        // The model's step and the line's polling: 1 ms (a 115 200 baud frame takes ~1 ms).
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Read what arrived and answer every whole request; false when the client left.
fn answer(
    stream: &mut TcpStream,
    buf: &mut Vec<u8>,
    g: &mut Gripper,
    faults: &Faults,
    stats: &Mutex<EmulatorStats>,
) -> std::io::Result<bool> {
    let mut chunk = [0u8; 256];
    match stream.read(&mut chunk) {
        Ok(0) => return Ok(false),
        Ok(n) => buf.extend_from_slice(&chunk[..n]),
        Err(e) if e.kind() == ErrorKind::WouldBlock => {}
        Err(e) => return Err(e),
    }
    let lock = || stats.lock().unwrap_or_else(|e| e.into_inner());
    let mut out = [0u8; MAX_FRAME];
    while let Some(len) = request_len(buf) {
        if len > MAX_FRAME {
            // Not a frame this slave could answer: the line is out of step; resynchronise.
            buf.clear();
            lock().bad_frames += 1;
            break;
        }
        if buf.len() < len {
            break;
        }
        let n = match decode_request(&buf[..len]) {
            Ok((slave, _)) if slave != SLAVE => 0, // another slave's request: silence
            Ok((_, req)) => serve_request(&req, g, faults, &mut out, stats),
            Err(RtuError::Unsupported(f)) => {
                lock().exceptions += 1;
                encode_exception(SLAVE, f, 1, &mut out)
            }
            Err(_) => {
                // A corrupt frame: a slave answers nothing; drop what is buffered.
                buf.clear();
                lock().bad_frames += 1;
                break;
            }
        };
        buf.drain(..len);
        if n > 0 {
            stream.set_nonblocking(false)?;
            let r = stream.write_all(&out[..n]);
            stream.set_nonblocking(true)?;
            r?;
            lock().answered += 1;
        }
    }
    Ok(true)
}

fn serve_request(
    req: &Request,
    g: &mut Gripper,
    faults: &Faults,
    out: &mut [u8; MAX_FRAME],
    stats: &Mutex<EmulatorStats>,
) -> usize {
    let lock = || stats.lock().unwrap_or_else(|e| e.into_inner());
    match *req {
        Request::ReadInputRegisters { address, count }
            if address >= STATUS_ADDRESS
                && (address - STATUS_ADDRESS + count) as usize <= MAX_REGISTERS
                && count > 0 =>
        {
            let mut regs = [0u16; MAX_REGISTERS];
            regs[..REGISTERS].copy_from_slice(&g.status(faults).to_registers());
            let from = (address - STATUS_ADDRESS) as usize;
            encode_read_answer(SLAVE, &regs[from..from + count as usize], out)
        }
        Request::WriteMultipleRegisters {
            address,
            count,
            values,
        } if address == ACTION_ADDRESS
            && (REGISTERS..=MAX_REGISTERS).contains(&(count as usize)) =>
        {
            let regs = [values[0], values[1], values[2]];
            let mut r = EpickRequest::from_registers(&regs);
            if r.mode == Mode::Automatic && r.regulate && r.pressure_request_kpa < ATMOSPHERE_KPA {
                // Automatic mode picks its own level and threshold.
                r.pressure_request_kpa = 10;
                r.min_pressure_kpa = 90;
            }
            g.write(r);
            encode_write_answer(SLAVE, address, count, out)
        }
        _ => {
            lock().exceptions += 1;
            encode_exception(SLAVE, req.function(), 2, out)
        }
    }
}
