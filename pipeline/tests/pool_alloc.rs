//! The hot path's pool allocator as the global allocator of this test binary: what an armed
//! thread allocates comes from its pool, blocks find their way back from any thread, an
//! exhausted pool falls back to the system allocator, a pool released with blocks out stays
//! valid.

use dynamo_pipeline::pool_alloc::{
    arm, disarm, mark_installed, orphaned_pools, thread_pooled_allocations,
    thread_system_allocations, PoolAllocator, ThreadPool,
};
use std::sync::mpsc::sync_channel;

#[global_allocator]
static ALLOCATOR: PoolAllocator = PoolAllocator;

fn pool(bytes: usize) -> ThreadPool {
    mark_installed();
    ThreadPool::reserve(bytes).expect("reserve a pool")
}

/// (system, pooled) allocations of this thread.
fn counts() -> (u64, u64) {
    (thread_system_allocations(), thread_pooled_allocations())
}

/// Run `f` armed; add its system and pooled allocations to `tally`.
fn armed<T>(tally: &mut (u64, u64), f: impl FnOnce() -> T) -> T {
    let before = counts();
    arm();
    let out = f();
    disarm();
    let after = counts();
    tally.0 += after.0 - before.0;
    tally.1 += after.1 - before.1;
    out
}

#[test]
fn an_armed_thread_allocates_from_its_pool_and_keeps_its_data() {
    let _pool = pool(1 << 20);
    let before = counts();
    arm();
    let mut v: Vec<u64> = Vec::new();
    for i in 0..10_000u64 {
        v.push(i * 3); // grows by realloc, inside the pool
    }
    let boxed = Box::new([7u8; 300]);
    let aligned = std::alloc::Layout::from_size_align(100, 4096).unwrap();
    // SAFETY: non-zero size.
    let page = unsafe { std::alloc::alloc(aligned) };
    disarm();
    let after = counts();
    assert_eq!(after.0, before.0, "no system allocation while armed");
    assert!(
        after.1 - before.1 >= 10,
        "pooled: {:?} -> {:?}",
        before,
        after
    );
    assert!(v.iter().enumerate().all(|(i, &x)| x == i as u64 * 3));
    assert!(boxed.iter().all(|&b| b == 7));
    assert_eq!(page as usize % 4096, 0, "alignment kept");
    // SAFETY: allocated above with this layout.
    unsafe { std::alloc::dealloc(page, aligned) };
    drop(v);
    drop(boxed);
}

#[test]
fn a_thread_without_arming_uses_the_system_allocator() {
    let _pool = pool(1 << 16);
    let before = counts();
    let b = Box::new(5u32);
    let after = counts();
    assert_eq!(after.1, before.1);
    assert_eq!(after.0, before.0 + 1);
    drop(b);
}

/// Blocks freed on another thread come back to the pool: a 128 KiB pool serves 2 000 blocks
/// of 16 KiB, each dropped by a second thread (at most three live at once, and TLSF's
/// size-class rounding needs headroom: 64 KiB fell back 13 times); without the remote frees
/// it would be empty after eight.
#[test]
fn blocks_freed_on_another_thread_return_to_the_pool() {
    let _pool = pool(128 << 10);
    let (tx, rx) = sync_channel::<Box<[u8]>>(1);
    let freer = std::thread::spawn(move || {
        let mut sum = 0u64;
        for b in rx {
            sum += b[0] as u64 + b[b.len() - 1] as u64;
        }
        sum
    });
    let mut tally = (0, 0);
    let mut expected = 0u64;
    for i in 0..2_000u32 {
        let b = armed(&mut tally, || {
            vec![(i % 251) as u8; 16 << 10].into_boxed_slice()
        });
        expected += 2 * (i % 251) as u64;
        tx.send(b).unwrap();
    }
    drop(tx);
    let sum = freer.join().unwrap();
    assert_eq!(sum, expected, "contents intact across threads");
    assert_eq!(tally, (0, 2_000), "every block came from the pool");
}

#[test]
fn an_exhausted_pool_falls_back_to_the_system_allocator() {
    let _pool = pool(64 << 10);
    let before = counts();
    arm();
    let big = vec![1u8; 1 << 20];
    let small = Box::new(2u64);
    disarm();
    let after = counts();
    assert_eq!(after.0, before.0 + 1, "the 1 MiB vector from the system");
    assert_eq!(after.1, before.1 + 1, "the box from the pool");
    assert_eq!(big.iter().map(|&b| b as usize).sum::<usize>(), 1 << 20);
    assert_eq!(*small, 2);
}

/// A pool released while one of its blocks lives elsewhere stays mapped: the block is still
/// readable and can be freed later by anyone.
#[test]
fn a_pool_released_with_a_block_out_stays_valid() {
    let (tx, rx) = sync_channel::<Box<[u64; 64]>>(1);
    let before = orphaned_pools();
    std::thread::spawn(move || {
        let _pool = pool(1 << 16);
        arm();
        let b = Box::new([42u64; 64]);
        disarm();
        tx.send(b).unwrap();
    })
    .join()
    .unwrap();
    let b = rx.recv().unwrap();
    assert!(orphaned_pools() > before);
    assert!(b.iter().all(|&x| x == 42));
    drop(b);
}

/// Two armed threads trading blocks back and forth: each frees the other's blocks while
/// allocating its own, 20 000 times.
#[test]
fn two_armed_threads_trading_blocks_stay_consistent() {
    let (to_b, from_a) = sync_channel::<Vec<u32>>(4);
    let (to_a, from_b) = sync_channel::<Vec<u32>>(4);
    let b = std::thread::spawn(move || {
        let _pool = pool(1 << 20);
        let mut tally = (0, 0);
        for v in from_a {
            let reply: Vec<u32> = armed(&mut tally, || {
                let r = v.iter().map(|x| x + 1).collect();
                drop(v);
                r
            });
            if to_a.send(reply).is_err() {
                break;
            }
        }
        tally
    });
    let _pool = pool(1 << 20);
    let mut tally = (0, 0);
    for i in 0..20_000u32 {
        let v: Vec<u32> = armed(&mut tally, || (0..(i % 97 + 1)).map(|k| k + i).collect());
        to_b.send(v).unwrap();
        let r = from_b.recv().unwrap();
        assert!(r.iter().enumerate().all(|(k, &x)| x == k as u32 + i + 1));
        armed(&mut tally, || drop(r));
    }
    drop(to_b);
    let b_tally = b.join().unwrap();
    assert_eq!(tally, (0, 20_000), "thread A: all from its pool");
    assert_eq!(b_tally, (0, 20_000), "thread B: all from its pool");
}
