//! `RetainLarge` as this test binary's global allocator: large blocks are reused by class,
//! zeroed when asked, kept only within the budget, and safe across threads; and the lean-heap
//! calls (`map_large_blocks`, `trim_heap`).

use dv_tract::alloc::RetainLarge;
use std::alloc::System;

#[global_allocator]
static GLOBAL: RetainLarge<System> = RetainLarge::new(System, 64 << 20);

const BIG: usize = 3 << 20; // 3 MiB: a class of its own (quarter octaves of 2 MiB)

/// The tests share the global cache: run them one at a time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn a_freed_large_block_is_reused_and_zeroed_on_request() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    GLOBAL.set_budget(64 << 20);
    GLOBAL.release();
    let mut a = vec![7u8; BIG];
    a[BIG - 1] = 9;
    let pa = a.as_ptr();
    drop(a);
    assert!(GLOBAL.retained() >= BIG, "retained {}", GLOBAL.retained());
    // A slightly smaller request of the same class gets the same block, zeroed.
    let b = vec![0u8; BIG - 4096];
    assert_eq!(b.as_ptr(), pa, "the retained block is handed out again");
    assert!(b.iter().all(|&v| v == 0), "alloc_zeroed zeroes a reused block");
    assert_eq!(GLOBAL.retained(), 0);
    drop(b);
    GLOBAL.release();
    assert_eq!(GLOBAL.retained(), 0);
}

#[test]
fn nothing_is_kept_past_the_budget() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    GLOBAL.release();
    GLOBAL.set_budget(0);
    drop(vec![1u8; BIG]);
    assert_eq!(GLOBAL.retained(), 0, "budget 0 keeps nothing");
    GLOBAL.set_budget(4 << 20);
    drop(vec![1u8; BIG]);
    drop(vec![1u8; BIG + (1 << 20)]); // another class: over the 4 MiB budget, freed
    assert!(GLOBAL.retained() <= 4 << 20, "retained {}", GLOBAL.retained());
    // Small blocks are never retained.
    drop(vec![1u8; 1000]);
    assert!(GLOBAL.retained() <= 4 << 20);
    GLOBAL.release();
    GLOBAL.set_budget(64 << 20);
}

#[test]
fn trim_to_frees_the_largest_blocks_down_to_its_bound() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    GLOBAL.release();
    GLOBAL.set_budget(64 << 20);
    drop(vec![1u8; BIG]); // class 3 MiB
    drop(vec![1u8; 6 << 20]); // class 6 MiB
    drop(vec![1u8; 1 << 20]); // class 1 MiB
    let all = GLOBAL.retained();
    assert!(all >= 10 << 20, "retained {all}");
    GLOBAL.trim_to(all); // already within: nothing freed
    assert_eq!(GLOBAL.retained(), all);
    GLOBAL.trim_to(5 << 20); // the 6 MiB block goes first, leaving 3 + 1 MiB
    let left = GLOBAL.retained();
    assert!(((4 << 20)..=(5 << 20)).contains(&left), "retained {left}");
    GLOBAL.trim_to(0);
    assert_eq!(GLOBAL.retained(), 0);
    assert_eq!(GLOBAL.budget(), 64 << 20, "trimming leaves the budget alone");
}

#[test]
fn realloc_keeps_the_contents_across_classes() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut v: Vec<u32> = (0..1000).collect(); // small
    for n in [100_000usize, 1_000_000, 3_000_000] {
        let old = v.len() as u32;
        v.extend(old..n as u32); // grows through realloc into large classes
        assert!(v.iter().enumerate().all(|(i, &x)| x == i as u32), "at {n}");
    }
    v.truncate(10);
    v.shrink_to_fit(); // large to small
    assert_eq!(v, (0..10).collect::<Vec<u32>>());
}

#[test]
fn threads_allocating_large_blocks_see_their_own_data() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    std::thread::scope(|s| {
        for t in 0..4u8 {
            s.spawn(move || {
                for round in 0..50usize {
                    let n = (1 << 20) + (round % 3) * (300 << 10);
                    let v = vec![t; n];
                    assert!(v.iter().all(|&x| x == t), "thread {t} round {round}");
                }
            });
        }
    });
}

/// Resident bytes of this process (`/proc/self/statm`), where Linux reports them.
fn resident() -> Option<usize> {
    let s = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: usize = s.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * 4096)
}

/// `Options::lean_heap`'s two calls: under glibc a block past the threshold set by
/// `map_large_blocks` is resident while used and gone from RSS once freed; elsewhere both
/// calls report that they did nothing.
#[test]
fn lean_heap_calls_hand_large_blocks_back_to_the_os() {
    use dv_tract::alloc::{map_large_blocks, trim_heap};
    use std::alloc::{GlobalAlloc, Layout};
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let glibc = cfg!(all(target_os = "linux", target_env = "gnu"));
    assert!(!map_large_blocks(usize::MAX), "a threshold past c_int is refused");
    assert_eq!(map_large_blocks(1 << 20), glibc);
    if !glibc {
        assert!(!trim_heap());
        return;
    }
    let size = 24 << 20;
    let layout = Layout::from_size_align(size, 64).expect("layout");
    let before = resident().expect("statm");
    #[allow(unsafe_code)]
    // SAFETY: a non-zero layout; the block is written within its size and freed once, with
    // the same layout, straight to the C heap (not through the retaining global allocator).
    let touched = unsafe {
        let p = System.alloc(layout);
        assert!(!p.is_null());
        std::ptr::write_bytes(p, 1, size);
        let touched = resident().expect("statm");
        System.dealloc(p, layout);
        touched
    };
    let after = resident().expect("statm");
    assert!(touched >= before + size - (1 << 20), "{before} -> {touched}");
    assert!(after + size - (1 << 20) <= touched, "freed: {touched} -> {after}");
    trim_heap(); // whatever it releases, it must not disturb the heap
    let v = vec![3u8; 1 << 16];
    assert!(v.iter().all(|&b| b == 3));
}

/// Kilobytes of anonymous memory the kernel backs with huge pages in this process now.
fn anon_huge_kb() -> Option<u64> {
    let rollup = std::fs::read_to_string("/proc/self/smaps_rollup").ok()?;
    let line = rollup.lines().find(|l| l.starts_with("AnonHugePages:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// Kilobytes of huge pages a plain 8 MB map marked `MADV_HUGEPAGE` gets when touched: the
/// control for [`huge_pages_back_fresh_large_blocks`] (0 where the kernel grants none now:
/// THP off, or none free; this build machine's kernel stopped granting them mid-session).
#[cfg(target_os = "linux")]
fn control_huge_kb() -> u64 {
    const N: usize = 8 << 20;
    let before = anon_huge_kb().unwrap_or(0);
    #[allow(unsafe_code)]
    // SAFETY: a fresh private anonymous map of N bytes, advised and written only inside
    // itself, unmapped once with the same length; nothing else points into it.
    let during = unsafe {
        let p = libc::mmap(
            std::ptr::null_mut(),
            N,
            libc::PROT_READ | libc::PROT_WRITE,
            libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
            -1,
            0,
        );
        if p == libc::MAP_FAILED {
            return 0;
        }
        let start = (p as usize).next_multiple_of(2 << 20);
        libc::madvise(start as *mut libc::c_void, 4 << 20, libc::MADV_HUGEPAGE);
        std::ptr::write_bytes(start as *mut u8, 1, 4 << 20);
        let during = anon_huge_kb().unwrap_or(0);
        libc::munmap(p, N);
        during
    };
    during.saturating_sub(before)
}

/// Whether the mapping holding `addr` is advised `MADV_HUGEPAGE` (`hg` in its `VmFlags`,
/// `/proc/self/smaps`): what the allocator asked, whether or not the kernel grants pages now.
#[cfg(target_os = "linux")]
fn advised_huge(addr: usize) -> Option<bool> {
    let smaps = std::fs::read_to_string("/proc/self/smaps").ok()?;
    let mut inside = false;
    for line in smaps.lines() {
        let head = line.split_whitespace().next().unwrap_or("");
        if let Some((a, b)) = head.split_once('-') {
            if let (Ok(a), Ok(b)) = (usize::from_str_radix(a, 16), usize::from_str_radix(b, 16)) {
                inside = (a..b).contains(&addr);
                continue;
            }
        }
        if inside {
            if let Some(flags) = line.strip_prefix("VmFlags:") {
                return Some(flags.split_whitespace().any(|f| f == "hg"));
            }
        }
    }
    None
}

/// With huge pages on, fresh large blocks (zeroed or not) hold their data like any other and
/// are advised `MADV_HUGEPAGE`; whenever the kernel grants huge pages to a plain marked map
/// (the control), it grants them to these blocks too.
#[test]
fn huge_pages_back_fresh_large_blocks() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    GLOBAL.release();
    GLOBAL.set_budget(0);
    // Fresh maps, as the pipeline's lean heap has them: a block from glibc's heap may reuse
    // pages an earlier test touched, which stay small.
    dv_tract::alloc::map_large_blocks(1 << 20);
    #[cfg(target_os = "linux")]
    let control = control_huge_kb();
    #[cfg(not(target_os = "linux"))]
    let control = 0;
    let before = anon_huge_kb().unwrap_or(0);
    GLOBAL.set_huge_pages(true);
    let n = 24 << 20; // spans at least ten whole 2 MB pages
    let zeroed = vec![0u8; n];
    assert!(zeroed.iter().all(|&v| v == 0));
    let mut v = vec![0u32; n / 4];
    for (i, x) in v.iter_mut().enumerate() {
        *x = i as u32;
    }
    let ours = anon_huge_kb().unwrap_or(0).saturating_sub(before);
    assert!(v.iter().enumerate().all(|(i, &x)| x == i as u32));
    #[cfg(target_os = "linux")]
    for (name, addr) in [("zeroed", zeroed.as_ptr() as usize), ("written", v.as_ptr() as usize)] {
        // A whole 2 MB page inside the block: the part the allocator marks.
        let inner = addr.next_multiple_of(2 << 20) + (2 << 20);
        assert_eq!(
            advised_huge(inner),
            Some(true),
            "the {name} block is not advised MADV_HUGEPAGE"
        );
    }
    GLOBAL.set_huge_pages(false);
    drop((zeroed, v));
    if control >= 2048 {
        assert!(
            ours >= 2048,
            "a plain marked map got {control} kB of huge pages, the blocks {ours} kB"
        );
    } else {
        eprintln!("the kernel grants no huge pages here now (control {control} kB): contents checked only");
    }
}
