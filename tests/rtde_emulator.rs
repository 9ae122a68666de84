//! The RTDE client against the controller emulator, over TCP on 127.0.0.1: the stream's
//! values, recipe errors, each fault ending in its named error and a reconnect recovering,
//! and servo targets written through input registers that the emulated arm follows.

use dynamo_rtde::emulator::{
    sine_position, ContactModel, EmulatorConfig, Motion, CYCLE_S, MODE_PUSH, SERVO_INPUTS,
    SERVO_WATCHDOG,
};
use dynamo_rtde::protocol::Value;
use dynamo_rtde::variables::safety_status;
use dynamo_rtde::{ControllerSample, RtdeClient, RtdeEmulator, RtdeError, STATE_VARIABLES};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

const HOME: [f64; 6] = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0];
const T: Duration = Duration::from_secs(5);

fn sine() -> EmulatorConfig {
    EmulatorConfig {
        motion: Motion::Sine {
            amplitude_rad: 0.2,
            frequency_hz: 0.5,
        },
        ..EmulatorConfig::holding(HOME)
    }
}

fn streaming(emu: &RtdeEmulator) -> RtdeClient {
    let mut c = RtdeClient::connect(&emu.addr().to_string(), T).expect("connect");
    c.setup_outputs(500.0, &STATE_VARIABLES, T)
        .expect("output recipe");
    c.start(T).expect("start");
    c
}

fn sample(c: &mut RtdeClient, within: Duration) -> Result<ControllerSample, RtdeError> {
    let mut v = [Value::Bool(false); 12];
    c.recv_data(Instant::now() + within, &mut v)?;
    Ok(ControllerSample::from_values(&v))
}

#[test]
fn the_stream_carries_the_emulated_arm_at_500_hz() {
    let emu = RtdeEmulator::start("127.0.0.1:0", sine()).unwrap();
    let mut c = streaming(&emu);
    assert_eq!(c.version.major, 5);
    let n = 1000;
    let mut stamps = Vec::with_capacity(n);
    let mut arrivals = Vec::with_capacity(n);
    for _ in 0..n {
        let s = sample(&mut c, T).unwrap();
        arrivals.push(Instant::now());
        // Every joint is the emulator's function of the package's own timestamp.
        for (k, home) in HOME.iter().enumerate() {
            let want = sine_position(*home, k, 0.2, 0.5, s.timestamp_s);
            assert!(
                (s.actual_q[k] - want).abs() < 1e-12,
                "joint {k} at t {}",
                s.timestamp_s
            );
        }
        assert_eq!(s.safety_status, safety_status::NORMAL);
        stamps.push(s.timestamp_s);
    }
    // Controller time only moves forward, by whole-ish control cycles.
    let steps: Vec<f64> = stamps.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(steps.iter().all(|d| *d > 0.0), "timestamps must increase");
    // Rate and jitter as measured here (printed, not asserted: a shared VM).
    let span = arrivals[n - 1].duration_since(arrivals[0]).as_secs_f64();
    let mut gaps: Vec<f64> = arrivals
        .windows(2)
        .map(|w| w[1].duration_since(w[0]).as_secs_f64() * 1e6)
        .collect();
    gaps.sort_by(f64::total_cmp);
    println!(
        "rtde stream: {:.1} Hz over {n} packages, inter-arrival p50 {:.0} us p99 {:.0} us max {:.0} us",
        (n - 1) as f64 / span,
        gaps[gaps.len() / 2],
        gaps[gaps.len() * 99 / 100],
        gaps[gaps.len() - 1]
    );
    assert_eq!(c.packages, n as u64);
}

#[test]
fn a_variable_the_controller_lacks_is_named() {
    let emu = RtdeEmulator::start("127.0.0.1:0", EmulatorConfig::holding(HOME)).unwrap();
    let mut c = RtdeClient::connect(&emu.addr().to_string(), T).unwrap();
    let err = c
        .setup_outputs(500.0, &["timestamp", "actual_qq"], T)
        .unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, RtdeError::Variable { .. }), "{msg}");
    assert!(
        msg.contains("\"actual_qq\"") && msg.contains("NOT_FOUND"),
        "{msg}"
    );
    // Nothing listening: a connect error naming the address.
    drop(emu);
    let err = RtdeClient::connect("127.0.0.1:1", Duration::from_millis(200))
        .err()
        .unwrap();
    assert!(
        err.to_string().starts_with("127.0.0.1:1: cannot connect"),
        "{err}"
    );
}

#[test]
fn each_fault_ends_in_its_named_error_and_a_reconnect_recovers() {
    let emu = RtdeEmulator::start("127.0.0.1:0", sine()).unwrap();
    let addr = emu.addr().to_string();

    // A stall of 100 ms: a read with a 30 ms deadline times out, then the stream resumes.
    let mut c = streaming(&emu);
    sample(&mut c, T).unwrap();
    emu.faults().stall_ms.store(100, Ordering::Relaxed);
    let mut timed_out = false;
    for _ in 0..200 {
        match sample(&mut c, Duration::from_millis(30)) {
            Err(RtdeError::Timeout {
                what: "data package",
                timeout_ms: 30,
                ..
            }) => {
                timed_out = true;
                break;
            }
            Err(e) => panic!("{e}"),
            Ok(_) => {}
        }
    }
    assert!(timed_out, "the stall was not seen");
    let before = sample(&mut c, T).unwrap().timestamp_s;
    assert!(sample(&mut c, T).unwrap().timestamp_s > before);

    // A protective stop: reported in the stream, the arm holds.
    emu.faults().protective_stop.store(true, Ordering::Relaxed);
    let stopped = (0..500)
        .map(|_| sample(&mut c, T).unwrap())
        .find(|s| s.safety_status == safety_status::PROTECTIVE_STOP);
    let stopped = stopped.expect("protective stop reported");
    let later = (0..50).map(|_| sample(&mut c, T).unwrap()).last().unwrap();
    assert_eq!(
        later.actual_q, stopped.actual_q,
        "the arm halts in a protective stop"
    );
    emu.faults().protective_stop.store(false, Ordering::Relaxed);

    // A malformed package: a protocol error naming what is wrong.
    emu.faults().malformed.store(true, Ordering::Relaxed);
    let err = (0..500)
        .find_map(|_| sample(&mut c, T).err())
        .expect("malformed package seen");
    assert!(
        err.to_string()
            .contains("malformed package: package size 1"),
        "{err}"
    );

    // The connection dropped: closed, and a new connection streams again.
    let mut c = streaming(&emu);
    sample(&mut c, T).unwrap();
    emu.faults().drop_connection.store(true, Ordering::Relaxed);
    let err = (0..500)
        .find_map(|_| sample(&mut c, T).err())
        .expect("drop seen");
    assert!(matches!(err, RtdeError::Closed { .. }), "{err}");
    let mut c = RtdeClient::connect(&addr, T).unwrap();
    c.setup_outputs(500.0, &STATE_VARIABLES, T).unwrap();
    c.start(T).unwrap();
    assert!(sample(&mut c, T).unwrap().timestamp_s > 0.0);
    assert!(emu.stats().connections >= 3);
}

#[test]
fn servo_targets_in_input_registers_are_followed_within_the_speed_limit() {
    let emu = RtdeEmulator::start("127.0.0.1:0", EmulatorConfig::holding(HOME)).unwrap();
    let mut c = streaming(&emu);
    let names = SERVO_INPUTS;
    let inputs = c.setup_inputs(&names, T).unwrap();
    let target = [0.1, -1.5, 1.5, -1.6, -1.5, 0.05];
    let mut values: Vec<Value> = target.iter().map(|q| Value::F64(*q)).collect();
    values.extend([Value::I32(1), Value::I32(1)]);
    values.extend([Value::F64(0.0); 5]);
    c.send_inputs(&inputs, &values).unwrap();
    // 0.1 rad at 1 rad/s: 50 cycles; read until there (bounded by packages, not time).
    let mut reached = None;
    for i in 0..2000 {
        let s = sample(&mut c, T).unwrap();
        if s.actual_q
            .iter()
            .zip(&target)
            .all(|(a, b)| (a - b).abs() < 1e-9)
        {
            reached = Some(i);
            break;
        }
    }
    assert!(reached.is_some(), "the arm did not reach the servo target");
    let st = emu.stats();
    assert!(
        st.max_step_rad <= 1.0 * CYCLE_S + 1e-12,
        "step {}",
        st.max_step_rad
    );
    assert!(st.inputs_received >= 1 && st.servo_cycles >= 50);
    // No input for longer than the servo watchdog: servoing stops on its own, and a target
    // written afterwards with servoing off is not followed.
    let until = emu.stats().packages_sent + SERVO_WATCHDOG.as_millis() as u64; // 2 cycles/2 ms
    while emu.stats().packages_sent < until {
        sample(&mut c, T).unwrap();
    }
    assert_eq!(emu.stats().watchdog_stops, 1);
    let mut moved = target;
    moved[0] += 0.05;
    let mut values: Vec<Value> = moved.iter().map(|q| Value::F64(*q)).collect();
    values.extend([Value::I32(0), Value::I32(2)]);
    values.extend([Value::F64(0.0); 5]);
    c.send_inputs(&inputs, &values).unwrap();
    for _ in 0..100 {
        let s = sample(&mut c, T).unwrap();
        assert!(
            (s.actual_q[0] - target[0]).abs() < 1e-9,
            "held while servo is off"
        );
    }
}

/// Force mode (mode 2): the flange moves along the push direction only, through free space
/// to the object's surface, the object slides, and the force settles at the commanded push;
/// `actual_TCP_force` reports the reaction and the shared cup force the same magnitude.
#[test]
fn force_mode_pushes_along_the_direction_until_the_force_is_reached() {
    let cfg = EmulatorConfig::holding(HOME);
    let kin = cfg.kinematics;
    let emu = RtdeEmulator::start("127.0.0.1:0", cfg).unwrap();
    let mut c = streaming(&emu);
    let inputs = c.setup_inputs(&SERVO_INPUTS, T).unwrap();
    let start = kin.fk(&HOME);
    let v = start.rotation * nalgebra::Vector3::z(); // along the tool
    let push_n = 10.0;
    let mut values: Vec<Value> = HOME.iter().map(|q| Value::F64(*q)).collect();
    values.extend([Value::I32(MODE_PUSH), Value::I32(1)]);
    values.extend([v.x, v.y, v.z, push_n, 0.15].map(Value::F64));
    let mut last = ControllerSample::default();
    // 2 s of packages, the heartbeat input every 10 ms against the watchdog.
    for i in 0..1000 {
        if i % 5 == 0 {
            values[7] = Value::I32(i);
            c.send_inputs(&inputs, &values).unwrap();
        }
        last = sample(&mut c, T).unwrap();
    }
    let contact = ContactModel::default();
    let moved = kin.fk(&last.actual_q).translation.vector - start.translation.vector;
    let along = moved.dot(&v);
    let expected = contact.surface_m + contact.slide_m + push_n / contact.stiffness_n_per_m;
    assert!((along - expected).abs() < 1e-4, "{along} vs {expected}");
    assert!((moved - v * along).norm() < 1e-6, "off the line: {moved:?}");
    let f = nalgebra::Vector3::new(last.tcp_force[0], last.tcp_force[1], last.tcp_force[2]);
    assert!((-f.dot(&v) - push_n).abs() < 0.01, "{f:?}");
    let cup = f64::from_bits(emu.cup_force().load(Ordering::Relaxed));
    assert!((cup - push_n).abs() < 0.01, "{cup}");
    assert!(emu.stats().push_cycles > 500);
}
