//! The EPick client against the emulated gripper over Modbus RTU on TCP: activation, a grip
//! that seals under the push force and one that times out without it, a dropped object, a
//! stalled line, and the link thread's reconnect.

use dynamo_epick::client::EpickLink;
use dynamo_epick::emulator::{EmulatorConfig, EpickEmulator};
use dynamo_epick::{EpickClient, EpickError, EpickRequest, ObjectDetection};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

fn gripper() -> (EpickEmulator, Arc<AtomicU64>) {
    let force = Arc::new(AtomicU64::new(0f64.to_bits()));
    let emu =
        EpickEmulator::start("127.0.0.1:0", EmulatorConfig::default(), Arc::clone(&force)).unwrap();
    (emu, force)
}

/// Poll `c` until `done` holds, at most `limit`; the last status.
fn wait_for(
    c: &mut EpickClient,
    limit: Duration,
    done: impl Fn(&dynamo_epick::EpickStatus) -> bool,
) -> dynamo_epick::EpickStatus {
    let t0 = Instant::now();
    loop {
        let s = c.status().unwrap();
        if done(&s) || t0.elapsed() > limit {
            return s;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn a_grip_seals_under_the_push_force_and_times_out_without_it() {
    let (emu, force) = gripper();
    let addr = emu.addr().to_string();
    let mut c = EpickClient::connect(&addr, 9, Duration::from_millis(200)).unwrap();
    let s = c.activate(Duration::from_secs(2)).unwrap();
    assert!(s.is_operational());
    assert_eq!(s.pressure_kpa, 100);

    // Nothing under the cup: the vacuum stays near atmosphere and the grip times out.
    c.request(&EpickRequest::grip(60.0, 10.0, 0.3)).unwrap();
    let s = wait_for(&mut c, Duration::from_secs(2), |s| {
        s.object == ObjectDetection::NoObject
    });
    assert_eq!(s.object, ObjectDetection::NoObject, "{s:?}");
    assert!(s.pressure_kpa >= 97, "{s:?}");

    // Pressed on the object with more than the seal force: held at the requested vacuum.
    c.request(&EpickRequest::release()).unwrap();
    c.request(&EpickRequest::grip(60.0, 10.0, 2.0)).unwrap();
    force.store(12f64.to_bits(), Ordering::Relaxed);
    let s = wait_for(&mut c, Duration::from_secs(2), |s| {
        s.object == ObjectDetection::DetectedAtMaxVacuum
    });
    assert_eq!(s.object, ObjectDetection::DetectedAtMaxVacuum, "{s:?}");
    assert!(s.pressure_kpa <= 41, "{s:?}");
    // The force may go: the vacuum holds the object.
    // (Each status read is a round trip through the emulator's model step.)
    force.store(0f64.to_bits(), Ordering::Relaxed);
    for _ in 0..50 {
        let s = c.status().unwrap();
        assert!(s.object.holds(), "{s:?}");
    }

    // The object drops: the pressure rises and gOBJ reports it lost.
    emu.faults().drop_object.store(true, Ordering::Relaxed);
    let s = wait_for(&mut c, Duration::from_secs(2), |s| {
        s.object == ObjectDetection::NoObject
    });
    assert_eq!(s.object, ObjectDetection::NoObject, "{s:?}");
    assert_eq!(emu.stats().seals, 1);
}

#[test]
fn a_stalled_line_times_out_and_bad_requests_are_refused_by_name() {
    let (emu, _force) = gripper();
    let addr = emu.addr().to_string();
    let mut c = EpickClient::connect(&addr, 9, Duration::from_millis(100)).unwrap();
    c.activate(Duration::from_secs(2)).unwrap();
    emu.faults().stall_ms.store(300, Ordering::Relaxed);
    // The emulator takes the stall (resets the switch) before it answers anything else.
    let t0 = Instant::now();
    while emu.faults().stall_ms.load(Ordering::Relaxed) != 0 {
        assert!(t0.elapsed() < Duration::from_secs(5), "stall never taken");
        std::thread::sleep(Duration::from_millis(1));
    }
    let e = c.status().unwrap_err();
    assert!(matches!(e, EpickError::Timeout { function: 4, .. }), "{e}");
    assert_eq!(
        e.to_string(),
        "EPick: no answer to function 4 within 100 ms"
    );

    // A fresh connection (the old one is out of step) reads a register the gripper lacks;
    // its answer comes once the stall is over (within the 2 s read timeout).
    let mut raw = std::net::TcpStream::connect(&addr).unwrap();
    let mut frame = [0u8; dynamo_epick::rtu::MAX_FRAME];
    let req = dynamo_epick::rtu::Request::ReadInputRegisters {
        address: 0x0100,
        count: 1,
    };
    let n = req.encode(9, &mut frame);
    use std::io::{Read, Write};
    raw.write_all(&frame[..n]).unwrap();
    let mut answer = [0u8; 5];
    raw.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    raw.read_exact(&mut answer).unwrap();
    let e = req.decode_answer(9, &answer, &mut []).unwrap_err();
    assert_eq!(
        e.to_string(),
        "slave refused function 4: exception 2 (illegal data address)"
    );
}

#[test]
fn the_link_keeps_the_status_fresh_and_reconnects() {
    let (emu, force) = gripper();
    let link = EpickLink::start(&emu.addr().to_string(), Duration::from_millis(10)).unwrap();
    let t0 = Instant::now();
    while link.latest().is_none_or(|(s, _)| !s.is_operational()) {
        assert!(t0.elapsed() < Duration::from_secs(3), "never operational");
        std::thread::sleep(Duration::from_millis(5));
    }
    force.store(20f64.to_bits(), Ordering::Relaxed);
    link.post(&EpickRequest::grip(60.0, 10.0, 2.0));
    while !link.latest().is_some_and(|(s, _)| s.object.holds()) {
        assert!(t0.elapsed() < Duration::from_secs(5), "never held");
        std::thread::sleep(Duration::from_millis(5));
    }
    let (_, age) = link.latest().unwrap();
    assert!(age < Duration::from_millis(500), "{age:?}");

    // The line drops: the status goes stale, then the link is back and the grip request is
    // written again (the gripper still holds).
    emu.faults().drop_connection.store(true, Ordering::Relaxed);
    let t1 = Instant::now();
    while link.stats().connections < 2 {
        assert!(t1.elapsed() < Duration::from_secs(5), "{:?}", link.stats());
        std::thread::sleep(Duration::from_millis(5));
    }
    while !link.latest().is_some_and(|(s, _)| s.object.holds()) {
        assert!(t1.elapsed() < Duration::from_secs(5), "{:?}", link.latest());
        std::thread::sleep(Duration::from_millis(5));
    }
    let st = link.stats();
    assert!(
        st.faults.iter().any(|(k, _)| k == "closed" || k == "io"),
        "{st:?}"
    );
    // idle, the grip, and the grip again on the new connection; no reset (a reset would
    // drop a held object).
    assert_eq!((st.connections, st.requests), (2, 3), "{st:?}");
    assert_eq!(emu.stats().seals, 1);
}
