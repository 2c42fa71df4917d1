//! The per-frame path allocates nothing: a counting global allocator sees zero allocations
//! on this thread while the sampler runs a frame.

#![allow(unsafe_code)] // a GlobalAlloc impl is unsafe by definition

mod common;
use common::Toy;
use dv_core::{Grid, Pcg32, Preset, Sampler, TimeBias, VolumeData, VolumeView, Workspace, T};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);
thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(|c| c.get()) {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
        }
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `alloc` above with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn zero_allocations_per_frame() {
    const L: usize = 48;
    let grid = Grid::new(6, 10).unwrap();
    let volume = vec![0.0f32; L * grid.cells()];
    let view = VolumeView::new(VolumeData::F32(&volume), 1, L, grid.h(), grid.w()).unwrap();
    let bias = vec![[0.01f32; L]; T];
    for preset in Preset::ALL {
        let config = preset.config();
        let sampler = Sampler::<L>::new(config.clone(), TimeBias::new(&bias).unwrap()).unwrap();
        let mut slab = vec![0.0; Workspace::<L>::len(grid, &config)];
        let mut ws = Workspace::<L>::new(grid, &config, &mut slab).unwrap();
        let target: Vec<f32> = (0..grid.cells()).map(|i| (i % 40) as f32).collect();
        let mut toy = Toy::new(target);
        toy.gain = 1.0;
        let mut noise = Pcg32::new(9);
        let before = ALLOCS.load(Ordering::SeqCst);
        COUNTING.with(|c| c.set(true));
        for _ in 0..2 {
            sampler.run(&view, &mut toy, &mut noise, &mut ws).unwrap();
        }
        COUNTING.with(|c| c.set(false));
        assert_eq!(ALLOCS.load(Ordering::SeqCst) - before, 0, "{preset} allocated");
        assert!(toy.calls > 0);
    }
    // The counter itself works: an allocation while counting is seen.
    COUNTING.with(|c| c.set(true));
    let v = std::hint::black_box(vec![1u8; 64]);
    COUNTING.with(|c| c.set(false));
    assert!(ALLOCS.load(Ordering::SeqCst) >= 1);
    drop(v);
}
