//! An RTDE client for UR e-Series controllers: connect, negotiate protocol version 2, read
//! the controller's version, set up an output recipe (and input recipes), start, then read
//! data packages. Blocking I/O with deadlines on one socket, one thread; the buffers are
//! allocated at connect and reused for every package.

use crate::protocol::{
    decode_setup_answer, split_package, write_package, Command, ControllerVersion, FieldType,
    ProtocolError, Recipe, TextMessage, Value, PROTOCOL_VERSION,
};
use crate::variables::{input_type, output_type};
use std::io::{ErrorKind, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

/// Why the exchange with the controller failed; every variant names the peer.
#[derive(Debug, thiserror::Error)]
pub enum RtdeError {
    /// The TCP connection could not be made.
    #[error("{peer}: cannot connect: {error}")]
    Connect {
        /// host:port.
        peer: String,
        /// Why.
        error: std::io::Error,
    },
    /// Reading or writing failed.
    #[error("{peer}: {error}")]
    Io {
        /// host:port.
        peer: String,
        /// Why.
        error: std::io::Error,
    },
    /// The controller closed the connection.
    #[error("{peer}: connection closed by the controller")]
    Closed {
        /// host:port.
        peer: String,
    },
    /// Nothing arrived in time.
    #[error("{peer}: no {what} within {timeout_ms} ms")]
    Timeout {
        /// host:port.
        peer: String,
        /// What was awaited.
        what: &'static str,
        /// How long.
        timeout_ms: u64,
    },
    /// A package that is not RTDE.
    #[error("{peer}: malformed package: {error}")]
    Protocol {
        /// host:port.
        peer: String,
        /// What is wrong.
        error: ProtocolError,
    },
    /// The controller does not speak protocol version 2.
    #[error("{peer}: RTDE protocol version {version} refused by the controller")]
    VersionRefused {
        /// host:port.
        peer: String,
        /// The version asked for.
        version: u16,
    },
    /// A variable the controller does not have, holds for another client, or types
    /// differently from the RTDE guide.
    #[error("{peer}: {direction} variable {name:?}: {answer}")]
    Variable {
        /// host:port.
        peer: String,
        /// `output` or `input`.
        direction: &'static str,
        /// The variable.
        name: String,
        /// The controller's answer (`NOT_FOUND`, `IN_USE`, or its type vs the expected).
        answer: String,
    },
    /// Start or pause refused.
    #[error("{peer}: {what} refused by the controller")]
    Refused {
        /// host:port.
        peer: String,
        /// `start` or `pause`.
        what: &'static str,
    },
    /// A data package before any output recipe, or for another recipe.
    #[error("{peer}: data package for recipe {got}, expected {expected}")]
    WrongRecipe {
        /// host:port.
        peer: String,
        /// The negotiated output recipe (0: none).
        expected: u8,
        /// The package's.
        got: u8,
    },
}

/// Receive buffer: several packages' worth.
const BUFFER_BYTES: usize = 64 * 1024;

/// A connected client.
pub struct RtdeClient {
    peer: String,
    stream: TcpStream,
    buf: Vec<u8>,
    start: usize,
    end: usize,
    out: Vec<u8>,
    pkg: Vec<u8>,
    outputs: Option<Recipe>,
    /// The controller's software version (read at connect).
    pub version: ControllerVersion,
    /// The last text message the controller sent, if any.
    pub last_message: Option<TextMessage>,
    /// Data packages received.
    pub packages: u64,
    /// Data packages [`RtdeClient::recv_latest`] passed over for a newer one.
    pub skipped: u64,
}

impl RtdeClient {
    /// Connect to `addr` (host:port), negotiate protocol version 2 and read the controller's
    /// version, each step within `timeout`.
    pub fn connect(addr: &str, timeout: Duration) -> Result<Self, RtdeError> {
        let peer = addr.to_string();
        let sock = addr
            .to_socket_addrs()
            .map_err(|source| RtdeError::Connect {
                peer: peer.clone(),
                error: source,
            })?
            .next()
            .ok_or_else(|| RtdeError::Connect {
                peer: peer.clone(),
                error: std::io::Error::new(ErrorKind::NotFound, "no address"),
            })?;
        let stream =
            TcpStream::connect_timeout(&sock, timeout).map_err(|source| RtdeError::Connect {
                peer: peer.clone(),
                error: source,
            })?;
        let _ = stream.set_nodelay(true);
        let mut c = Self {
            peer,
            stream,
            buf: vec![0; BUFFER_BYTES],
            start: 0,
            end: 0,
            out: Vec::with_capacity(4096),
            pkg: Vec::with_capacity(4096),
            outputs: None,
            version: ControllerVersion::default(),
            last_message: None,
            packages: 0,
            skipped: 0,
        };
        let answer = c.request(
            Command::RequestProtocolVersion,
            &PROTOCOL_VERSION.to_be_bytes(),
            timeout,
        )?;
        if answer.first() != Some(&1) {
            return Err(RtdeError::VersionRefused {
                peer: c.peer.clone(),
                version: PROTOCOL_VERSION,
            });
        }
        let answer = c.request(Command::GetUrcontrolVersion, &[], timeout)?;
        c.version = ControllerVersion::decode(&answer).map_err(|source| c.protocol(source))?;
        Ok(c)
    }

    /// host:port.
    pub fn peer(&self) -> &str {
        &self.peer
    }

    fn protocol(&self, source: ProtocolError) -> RtdeError {
        RtdeError::Protocol {
            peer: self.peer.clone(),
            error: source,
        }
    }

    /// Set up the output recipe: `names` at `frequency_hz` (the controller's maximum is 500
    /// on e-Series). Every answered type is checked against the RTDE guide's.
    pub fn setup_outputs(
        &mut self,
        frequency_hz: f64,
        names: &[&str],
        timeout: Duration,
    ) -> Result<Recipe, RtdeError> {
        let mut payload = frequency_hz.to_be_bytes().to_vec();
        payload.extend_from_slice(names.join(",").as_bytes());
        let answer = self.request(Command::SetupOutputs, &payload, timeout)?;
        let recipe = self.check_setup("output", names, &answer, output_type)?;
        self.outputs = Some(recipe.clone());
        Ok(recipe)
    }

    /// Set up an input recipe of `names`.
    pub fn setup_inputs(&mut self, names: &[&str], timeout: Duration) -> Result<Recipe, RtdeError> {
        let answer = self.request(Command::SetupInputs, names.join(",").as_bytes(), timeout)?;
        self.check_setup("input", names, &answer, input_type)
    }

    fn check_setup(
        &self,
        direction: &'static str,
        names: &[&str],
        answer: &[u8],
        expected: fn(&str) -> Option<FieldType>,
    ) -> Result<Recipe, RtdeError> {
        let (id, types) = decode_setup_answer(answer).map_err(|e| self.protocol(e))?;
        let variable = |name: &str, answer: String| RtdeError::Variable {
            peer: self.peer.clone(),
            direction,
            name: name.to_string(),
            answer,
        };
        if types.len() != names.len() {
            return Err(variable(
                names.first().copied().unwrap_or(""),
                format!("{} types for {} names", types.len(), names.len()),
            ));
        }
        let mut parsed = Vec::with_capacity(names.len());
        for (name, t) in names.iter().zip(&types) {
            match FieldType::parse(t) {
                Some(ft) if expected(name).is_none_or(|e| e == ft) => parsed.push(ft),
                Some(ft) => {
                    return Err(variable(
                        name,
                        format!(
                            "typed {} by the controller, {} by the RTDE guide",
                            ft.name(),
                            expected(name).unwrap().name()
                        ),
                    ))
                }
                None => return Err(variable(name, t.clone())),
            }
        }
        if id == 0 {
            return Err(variable(
                names.first().copied().unwrap_or(""),
                "recipe refused (id 0)".into(),
            ));
        }
        Ok(Recipe {
            id,
            names: names.iter().map(|s| s.to_string()).collect(),
            types: parsed,
        })
    }

    /// Start the synchronisation loop.
    pub fn start(&mut self, timeout: Duration) -> Result<(), RtdeError> {
        self.accepted(Command::Start, "start", timeout)
    }

    /// Pause it (data packages stop; a later start resumes).
    pub fn pause(&mut self, timeout: Duration) -> Result<(), RtdeError> {
        self.accepted(Command::Pause, "pause", timeout)
    }

    /// Send `cmd` (no payload) and require the answer `u8 accepted = 1`.
    fn accepted(
        &mut self,
        cmd: Command,
        what: &'static str,
        timeout: Duration,
    ) -> Result<(), RtdeError> {
        let answer = self.request(cmd, &[], timeout)?;
        if answer.first() != Some(&1) {
            return Err(RtdeError::Refused {
                peer: self.peer.clone(),
                what,
            });
        }
        Ok(())
    }

    /// Send an input data package for `recipe`.
    pub fn send_inputs(&mut self, recipe: &Recipe, values: &[Value]) -> Result<(), RtdeError> {
        let mut payload = std::mem::take(&mut self.out);
        payload.clear();
        recipe.encode(values, &mut payload);
        let r = self.send(Command::DataPackage, &payload);
        self.out = payload;
        r
    }

    /// The next data package, decoded into `out` (one value per output variable), waiting at
    /// most until `deadline`. Text messages on the way are kept in `last_message`.
    pub fn recv_data(&mut self, deadline: Instant, out: &mut [Value]) -> Result<(), RtdeError> {
        loop {
            let (cmd, range) = self.read_package(deadline, "data package")?;
            match cmd {
                Command::DataPackage => {
                    let Some(recipe) = &self.outputs else {
                        return Err(RtdeError::WrongRecipe {
                            peer: self.peer.clone(),
                            expected: 0,
                            got: self.buf[range.start],
                        });
                    };
                    let payload = &self.buf[range];
                    if payload.first() != Some(&recipe.id) {
                        return Err(RtdeError::WrongRecipe {
                            peer: self.peer.clone(),
                            expected: recipe.id,
                            got: payload.first().copied().unwrap_or(0),
                        });
                    }
                    recipe
                        .decode(payload, out)
                        .map_err(|source| RtdeError::Protocol {
                            peer: self.peer.clone(),
                            error: source,
                        })?;
                    self.packages += 1;
                    return Ok(());
                }
                Command::TextMessage => self.keep_message(range),
                _ => {} // a late answer to an earlier request
            }
        }
    }

    /// The newest data package: the next one, or, when more arrived behind it in the same
    /// read, the last of them (a late reader catches up instead of working through old
    /// states, as UR's own client does). `skipped` counts the packages passed over.
    pub fn recv_latest(&mut self, deadline: Instant, out: &mut [Value]) -> Result<(), RtdeError> {
        self.recv_data(deadline, out)?;
        loop {
            match split_package(&self.buf[self.start..self.end]) {
                Ok(Some(p)) if p.command == Command::DataPackage => {
                    // Another whole package is already here: take it instead.
                    self.recv_data(deadline, out)?;
                    self.skipped += 1;
                }
                _ => return Ok(()),
            }
        }
    }

    fn keep_message(&mut self, range: std::ops::Range<usize>) {
        if let Ok(m) = TextMessage::decode(&self.buf[range]) {
            self.last_message = Some(m);
        }
    }

    fn send(&mut self, cmd: Command, payload: &[u8]) -> Result<(), RtdeError> {
        self.pkg.clear();
        write_package(&mut self.pkg, cmd, payload);
        self.stream
            .write_all(&self.pkg)
            .map_err(|source| RtdeError::Io {
                peer: self.peer.clone(),
                error: source,
            })
    }

    /// Send a request and wait for the package of the same command (data packages and text
    /// messages on the way are set aside).
    fn request(
        &mut self,
        cmd: Command,
        payload: &[u8],
        timeout: Duration,
    ) -> Result<Vec<u8>, RtdeError> {
        self.send(cmd, payload)?;
        let deadline = Instant::now() + timeout;
        loop {
            let (got, range) = self.read_package(deadline, "answer")?;
            if got == cmd {
                return Ok(self.buf[range].to_vec());
            }
            if got == Command::TextMessage {
                self.keep_message(range);
            }
        }
    }

    /// The next whole package: its command and the payload's range in `buf`.
    fn read_package(
        &mut self,
        deadline: Instant,
        what: &'static str,
    ) -> Result<(Command, std::ops::Range<usize>), RtdeError> {
        let began = Instant::now();
        loop {
            match split_package(&self.buf[self.start..self.end]) {
                Ok(Some(p)) => {
                    let from = self.start + crate::protocol::HEADER_BYTES;
                    let range = from..from + p.payload.len();
                    let command = p.command;
                    self.start += p.len;
                    return Ok((command, range));
                }
                Ok(None) => {}
                Err(source) => return Err(self.protocol(source)),
            }
            // Compact, then read more.
            if self.start > 0 {
                self.buf.copy_within(self.start..self.end, 0);
                self.end -= self.start;
                self.start = 0;
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(self.timeout(what, deadline, began));
            }
            self.stream
                .set_read_timeout(Some((deadline - now).max(Duration::from_micros(100))))
                .map_err(|source| RtdeError::Io {
                    peer: self.peer.clone(),
                    error: source,
                })?;
            match self.stream.read(&mut self.buf[self.end..]) {
                Ok(0) => {
                    return Err(RtdeError::Closed {
                        peer: self.peer.clone(),
                    })
                }
                Ok(n) => self.end += n,
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                    return Err(self.timeout(what, deadline, began));
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(source) => {
                    return Err(RtdeError::Io {
                        peer: self.peer.clone(),
                        error: source,
                    })
                }
            }
        }
    }

    fn timeout(&self, what: &'static str, deadline: Instant, began: Instant) -> RtdeError {
        RtdeError::Timeout {
            peer: self.peer.clone(),
            what,
            timeout_ms: (deadline.saturating_duration_since(began).as_secs_f64() * 1e3).round()
                as u64,
        }
    }
}

/// The output variables the robot bridge reads (the RTDE issue's list).
pub const STATE_VARIABLES: [&str; 12] = [
    "timestamp",
    "actual_q",
    "actual_qd",
    "target_q",
    "runtime_state",
    "robot_mode",
    "safety_status",
    "actual_TCP_force",
    "actual_digital_input_bits",
    "actual_digital_output_bits",
    "tool_analog_input0",
    "tool_analog_input1",
];

/// One package of [`STATE_VARIABLES`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControllerSample {
    /// Controller time since its start, seconds.
    pub timestamp_s: f64,
    /// Joint positions, rad.
    pub actual_q: [f64; 6],
    /// Joint velocities, rad/s.
    pub actual_qd: [f64; 6],
    /// Commanded joint positions, rad.
    pub target_q: [f64; 6],
    /// Program state (`runtime_state`).
    pub runtime_state: u32,
    /// `robot_mode` ([`crate::variables::robot_mode`]).
    pub robot_mode: i32,
    /// `safety_status` ([`crate::variables::safety_status`]).
    pub safety_status: i32,
    /// TCP wrench, N and Nm, base frame.
    pub tcp_force: [f64; 6],
    /// Digital inputs (bits 0-7 standard, 8-15 configurable, 16-17 tool).
    pub digital_inputs: u64,
    /// Digital outputs.
    pub digital_outputs: u64,
    /// Tool analog inputs 0 and 1.
    pub tool_analog_inputs: [f64; 2],
}

impl ControllerSample {
    /// From the values of a [`STATE_VARIABLES`] recipe.
    pub fn from_values(v: &[Value; 12]) -> Self {
        let v6 = |x: &Value| {
            if let Value::V6(a) = x {
                *a
            } else {
                [f64::NAN; 6]
            }
        };
        Self {
            timestamp_s: v[0].as_f64(),
            actual_q: v6(&v[1]),
            actual_qd: v6(&v[2]),
            target_q: v6(&v[3]),
            runtime_state: v[4].as_f64() as u32,
            robot_mode: v[5].as_f64() as i32,
            safety_status: v[6].as_f64() as i32,
            tcp_force: v6(&v[7]),
            digital_inputs: if let Value::U64(b) = v[8] { b } else { 0 },
            digital_outputs: if let Value::U64(b) = v[9] { b } else { 0 },
            tool_analog_inputs: [v[10].as_f64(), v[11].as_f64()],
        }
    }
}
