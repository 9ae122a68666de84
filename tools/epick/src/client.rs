//! An EPick master over a TCP byte stream (the UR tool connector's RS485 socket, port 54321,
//! or an RS485 gateway): one request at a time, each answer awaited with a deadline, buffers
//! on the stack.
//!
//! [`EpickLink`] runs a client on its own thread, so the robot bridge's 500 Hz loop never
//! waits on the 115 200 baud line: it polls the status every `poll_period`, writes a new
//! action request when one is posted, and hands both over through atomics (no lock on
//! either side). A failed exchange closes the connection and the link reconnects (and
//! re-activates) after a back-off; its status then ages, and the executor treats a status
//! older than its limit as a gripper fault.

use crate::registers::{EpickRequest, EpickStatus, ACTION_ADDRESS, REGISTERS, STATUS_ADDRESS};
use crate::rtu::{Request, RtuError, EXCEPTION_LEN, MAX_FRAME};
use serde::Serialize;
use std::io::{ErrorKind, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use thiserror::Error;

/// The UR e-Series tool communication socket (RS485 URCap / ROS driver), TCP.
pub const UR_TOOL_SOCKET_PORT: u16 = 54321;

/// Why a gripper exchange failed.
#[derive(Debug, Error)]
pub enum EpickError {
    /// No connection to `addr`.
    #[error("EPick at {addr}: cannot connect: {error}")]
    Connect {
        /// host:port.
        addr: String,
        /// The socket error.
        error: std::io::Error,
    },
    /// The stream failed.
    #[error("EPick: {0}")]
    Io(std::io::Error),
    /// The stream closed.
    #[error("EPick: the connection was closed")]
    Closed,
    /// No (whole) answer in time.
    #[error("EPick: no answer to function {function} within {timeout_ms} ms")]
    Timeout {
        /// The request's function.
        function: u8,
        /// The limit, ms.
        timeout_ms: u64,
    },
    /// A frame was wrong, or the gripper refused the request.
    #[error("EPick: {0}")]
    Rtu(RtuError),
    /// The gripper did not become operational.
    #[error("EPick: not operational {waited_ms} ms after activation (gSTA {activation_status}, fault {fault})")]
    NotOperational {
        /// gSTA at the end.
        activation_status: u8,
        /// gFLT's name.
        fault: &'static str,
        /// How long it waited, ms.
        waited_ms: u64,
    },
}

impl From<std::io::Error> for EpickError {
    fn from(e: std::io::Error) -> Self {
        Self::Io(e)
    }
}

impl From<RtuError> for EpickError {
    fn from(e: RtuError) -> Self {
        Self::Rtu(e)
    }
}

impl EpickError {
    /// A short name for tallies.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Connect { .. } => "connect",
            Self::Io(_) => "io",
            Self::Closed => "closed",
            Self::Timeout { .. } => "timeout",
            Self::Rtu(RtuError::Crc { .. }) => "crc",
            Self::Rtu(RtuError::Exception { .. }) => "exception",
            Self::Rtu(_) => "malformed",
            Self::NotOperational { .. } => "not_operational",
        }
    }
}

/// One connection to a gripper.
pub struct EpickClient {
    stream: TcpStream,
    slave: u8,
    timeout: Duration,
    frame: [u8; MAX_FRAME],
    answer: [u8; MAX_FRAME],
}

impl EpickClient {
    /// Connect to `addr` (host:port) for the gripper at Modbus address `slave`; every
    /// exchange must complete within `timeout`.
    pub fn connect(addr: &str, slave: u8, timeout: Duration) -> Result<Self, EpickError> {
        let connect_err = |error| EpickError::Connect {
            addr: addr.to_string(),
            error,
        };
        let sock = addr
            .to_socket_addrs()
            .map_err(connect_err)?
            .next()
            .ok_or_else(|| connect_err(std::io::Error::new(ErrorKind::NotFound, "no address")))?;
        let stream = TcpStream::connect_timeout(&sock, timeout).map_err(connect_err)?;
        stream.set_nodelay(true)?;
        Ok(Self {
            stream,
            slave,
            timeout,
            frame: [0; MAX_FRAME],
            answer: [0; MAX_FRAME],
        })
    }

    /// Send `req` and check its answer; a read's registers go to `regs`.
    fn exchange(&mut self, req: &Request, regs: &mut [u16]) -> Result<(), EpickError> {
        let deadline = Instant::now() + self.timeout;
        let n = req.encode(self.slave, &mut self.frame);
        self.stream.write_all(&self.frame[..n])?;
        // The shortest answer is an exception; its function byte tells which it is.
        self.read_until(EXCEPTION_LEN, deadline, req.function())?;
        let len = if self.answer[1] & 0x80 != 0 {
            EXCEPTION_LEN
        } else {
            req.answer_len()
        };
        if len > EXCEPTION_LEN {
            self.read_until(len, deadline, req.function())?;
        }
        req.decode_answer(self.slave, &self.answer[..len], regs)?;
        Ok(())
    }

    /// Read until `self.answer` holds `len` bytes: the first [`EXCEPTION_LEN`], then the rest.
    fn read_until(
        &mut self,
        len: usize,
        deadline: Instant,
        function: u8,
    ) -> Result<(), EpickError> {
        let start = if len == EXCEPTION_LEN {
            0
        } else {
            EXCEPTION_LEN
        };
        let mut have = start;
        while have < len {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(EpickError::Timeout {
                    function,
                    timeout_ms: self.timeout.as_millis() as u64,
                });
            }
            self.stream.set_read_timeout(Some(left))?;
            match self.stream.read(&mut self.answer[have..len]) {
                Ok(0) => return Err(EpickError::Closed),
                Ok(n) => have += n,
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(e.into()),
            }
        }
        Ok(())
    }

    /// The status registers.
    pub fn status(&mut self) -> Result<EpickStatus, EpickError> {
        let mut regs = [0u16; REGISTERS];
        self.exchange(
            &Request::ReadInputRegisters {
                address: STATUS_ADDRESS,
                count: REGISTERS as u16,
            },
            &mut regs,
        )?;
        Ok(EpickStatus::from_registers(&regs))
    }

    /// Write an action request.
    pub fn request(&mut self, r: &EpickRequest) -> Result<(), EpickError> {
        self.exchange(&Request::write(ACTION_ADDRESS, &r.to_registers()), &mut [])
    }

    /// Reset (rACT 0, clearing a fault), activate, and wait until operational (gSTA 3) at
    /// most `wait`.
    pub fn activate(&mut self, wait: Duration) -> Result<EpickStatus, EpickError> {
        let t0 = Instant::now();
        self.request(&EpickRequest::RESET)?;
        self.request(&EpickRequest::idle())?;
        loop {
            let s = self.status()?;
            if s.is_operational() {
                return Ok(s);
            }
            if t0.elapsed() > wait {
                return Err(EpickError::NotOperational {
                    activation_status: s.activation_status,
                    fault: s.fault.name(),
                    waited_ms: t0.elapsed().as_millis() as u64,
                });
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// What the link did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LinkStats {
    /// host:port.
    pub gripper: String,
    /// Connections made (each followed by an activation).
    pub connections: u64,
    /// Status reads that succeeded.
    pub polls: u64,
    /// Action requests written.
    pub requests: u64,
    /// Failed exchanges by kind.
    pub faults: Vec<(String, u64)>,
    /// The last failure.
    pub last_error: Option<String>,
    /// Exchange time (request out to answer in), p50 / max, microseconds.
    pub exchange_us: Option<[f64; 2]>,
}

/// The latest status and request, packed into atomics.
struct Shared {
    /// Status registers (48 bits) | a 16-bit counter of reads.
    status: AtomicU64,
    /// Nanoseconds since the link's epoch of that read; 0: none since the last connection.
    status_ns: AtomicU64,
    /// The posted request (48 bits) | a 16-bit generation.
    request: AtomicU64,
}

fn pack(regs: &[u16; REGISTERS], tag: u16) -> u64 {
    (regs[0] as u64) << 48 | (regs[1] as u64) << 32 | (regs[2] as u64) << 16 | tag as u64
}

fn unpack(w: u64) -> ([u16; REGISTERS], u16) {
    (
        [(w >> 48) as u16, (w >> 32) as u16, (w >> 16) as u16],
        w as u16,
    )
}

/// A gripper on its own thread; dropped: stopped (the vacuum is left as it is: releasing
/// an object in the air is the caller's decision).
pub struct EpickLink {
    shared: Arc<Shared>,
    epoch: Instant,
    stop: Arc<AtomicBool>,
    stats: Arc<Mutex<LinkStats>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl EpickLink {
    /// Connect to the gripper at `addr` (slave 9) and keep its status fresh every
    /// `poll_period`.
    pub fn start(addr: &str, poll_period: Duration) -> std::io::Result<Self> {
        let shared = Arc::new(Shared {
            status: AtomicU64::new(0),
            status_ns: AtomicU64::new(0),
            request: AtomicU64::new(pack(&EpickRequest::idle().to_registers(), 0)),
        });
        let epoch = Instant::now();
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(Mutex::new(LinkStats {
            gripper: addr.to_string(),
            ..Default::default()
        }));
        let (sh, st, sp, addr) = (
            Arc::clone(&shared),
            Arc::clone(&stats),
            Arc::clone(&stop),
            addr.to_string(),
        );
        let thread = std::thread::Builder::new()
            .name("dynamo-epick".into())
            .spawn(move || link_loop(&addr, poll_period, epoch, &sh, &sp, &st))?;
        Ok(Self {
            shared,
            epoch,
            stop,
            stats,
            thread: Some(thread),
        })
    }

    /// Post an action request; the link writes it before its next status read.
    pub fn post(&self, r: &EpickRequest) {
        let (_, generation) = unpack(self.shared.request.load(Ordering::Acquire));
        self.shared.request.store(
            pack(&r.to_registers(), generation.wrapping_add(1)),
            Ordering::Release,
        );
    }

    /// The latest status and its age; `None` before the first read of this connection.
    pub fn latest(&self) -> Option<(EpickStatus, Duration)> {
        let at = self.shared.status_ns.load(Ordering::Acquire);
        let (regs, _) = unpack(self.shared.status.load(Ordering::Acquire));
        (at != 0).then(|| {
            let age = self
                .epoch
                .elapsed()
                .saturating_sub(Duration::from_nanos(at));
            (EpickStatus::from_registers(&regs), age)
        })
    }

    /// The tally so far.
    pub fn stats(&self) -> LinkStats {
        self.stats.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Stop and join; the final tally (with the exchange times).
    pub fn stop(mut self) -> LinkStats {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.stats()
    }
}

impl Drop for EpickLink {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn link_loop(
    addr: &str,
    poll_period: Duration,
    epoch: Instant,
    shared: &Shared,
    stop: &AtomicBool,
    stats: &Mutex<LinkStats>,
) {
    let lock = || stats.lock().unwrap_or_else(|e| e.into_inner());
    let mut exchange_us: Vec<f64> = Vec::with_capacity(1 << 16);
    let mut backoff = Duration::from_millis(100);
    while !stop.load(Ordering::Relaxed) {
        let r = serve(
            addr,
            poll_period,
            epoch,
            shared,
            stop,
            stats,
            &mut exchange_us,
        );
        shared.status_ns.store(0, Ordering::Release);
        if let Err(e) = r {
            let mut s = lock();
            match s.faults.iter_mut().find(|(k, _)| k == e.kind()) {
                Some((_, n)) => *n += 1,
                None => s.faults.push((e.kind().to_string(), 1)),
            }
            s.last_error = Some(e.to_string());
        } else {
            backoff = Duration::from_millis(100);
        }
        let until = Instant::now() + backoff;
        while !stop.load(Ordering::Relaxed) && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(5));
        }
        backoff = (backoff * 2).min(Duration::from_secs(1));
    }
    if !exchange_us.is_empty() {
        exchange_us.sort_by(f64::total_cmp);
        lock().exchange_us = Some([
            exchange_us[exchange_us.len() / 2],
            exchange_us[exchange_us.len() - 1],
        ]);
    }
}

fn serve(
    addr: &str,
    poll_period: Duration,
    epoch: Instant,
    shared: &Shared,
    stop: &AtomicBool,
    stats: &Mutex<LinkStats>,
    exchange_us: &mut Vec<f64>,
) -> Result<(), EpickError> {
    let lock = || stats.lock().unwrap_or_else(|e| e.into_inner());
    let mut c = EpickClient::connect(addr, crate::registers::SLAVE, Duration::from_millis(100))?;
    // A gripper that is already operational may be holding an object: resetting it would
    // drop it. Only a gripper that is not is reset and activated.
    if !c.status()?.is_operational() {
        c.activate(Duration::from_secs(2))?;
    }
    lock().connections += 1;
    // Write the posted request first: after a reconnect the gripper holds what it held.
    let mut written: Option<u16> = None;
    let mut next = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let (req, generation) = unpack(shared.request.load(Ordering::Acquire));
        if written != Some(generation) {
            c.request(&EpickRequest::from_registers(&req))?;
            written = Some(generation);
            lock().requests += 1;
        }
        let t0 = Instant::now();
        let s = c.status()?;
        if exchange_us.len() < exchange_us.capacity() {
            exchange_us.push(t0.elapsed().as_secs_f64() * 1e6);
        }
        let (_, count) = unpack(shared.status.load(Ordering::Relaxed));
        shared.status.store(
            pack(&s.to_registers(), count.wrapping_add(1)),
            Ordering::Release,
        );
        shared
            .status_ns
            .store(epoch.elapsed().as_nanos().max(1) as u64, Ordering::Release);
        lock().polls += 1;
        next += poll_period;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
    }
    Ok(())
}
