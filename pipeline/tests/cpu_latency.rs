//! The PM QoS CPU latency request against the real kernel interface (/dev/cpu_dma_latency):
//! in force while held, withdrawn when dropped; where the device cannot be opened, the error
//! names the setting and the device.

use dynamo_pipeline::rt::{cpu_latency_in_force_us, request_cpu_latency, CPU_LATENCY_DEVICE};

#[test]
fn a_cpu_latency_request_holds_while_alive_and_is_withdrawn_on_drop() {
    const ASKED_US: u32 = 17;
    let before = cpu_latency_in_force_us();
    match request_cpu_latency(ASKED_US) {
        Ok(request) => {
            assert_eq!(request.latency_us, ASKED_US);
            let before = before.expect("the device opened for writing can be read");
            let during = cpu_latency_in_force_us().unwrap();
            assert_eq!(during, before.min(ASKED_US as i32), "before {before}");
            drop(request);
            assert_eq!(
                cpu_latency_in_force_us().unwrap(),
                before,
                "withdrawn on drop"
            );
        }
        Err(e) => {
            println!("no access here: {e}");
            assert!(e.contains("pipeline.cpu_latency_us = 17"), "{e}");
            assert!(e.contains(CPU_LATENCY_DEVICE), "{e}");
        }
    }
}
