//! The frame path never copies: the renderer writes into the loaned sample, and the Mat the
//! detector reads is a header over the received sample's bytes in shared memory.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use testbed_config::Config;
use testbed_ipc_types::FrameHeader;
use testbed_pipeline::channel;
use testbed_scene::body::Body;
use testbed_sim::scene;
use testbed_vision::frame::borrow_mono8;
use testbed_vision::markers::marker_bitmaps;

#[test]
fn the_detector_reads_the_shared_memory_sample_in_place() {
    let config =
        Config::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml"))
            .unwrap();
    let domain = format!("test-zero-copy-{}", std::process::id());
    let node = channel::node("zero-copy-test").unwrap();
    let (w, h) = (config.camera.width_px as usize, config.camera.height_px as usize);
    // The pipeline's own frames channel and ports, as capture and detect open them.
    let frames = channel::frames(&node, &config, &domain).unwrap();
    let sender = frames.sender(w * h).unwrap();
    let receiver = frames.receiver().unwrap();
    let body = Body::from_config(&config.body).unwrap();
    let mut renderer = scene::renderer(
        &config,
        &body,
        marker_bitmaps(config.body.marker_dictionary, body.pads.len()).unwrap(),
    )
    .unwrap();

    let mut sample = sender.publisher.loan_slice_uninit(w * h).unwrap();
    let loaned = sample.payload_mut().as_ptr() as usize;
    renderer
        .render(
            &scene::scene(&config, 0.3, 0.0, &config.run.first_light(), 1, 0),
            sample.payload_mut(),
        )
        .unwrap();
    *sample.user_header_mut() =
        FrameHeader { seq: 7, width: w as u32, height: h as u32, ..FrameHeader::default() };
    // SAFETY: render() succeeded, so every byte is written.
    unsafe { sample.assume_init() }.send().unwrap();

    let received = receiver.receive().unwrap().expect("a frame");
    assert_eq!(received.user_header().seq, 7);
    let payload = received.payload();
    let mat = borrow_mono8(payload, w, h).unwrap();
    use opencv::prelude::MatTraitConst;
    assert_eq!(
        mat.data() as usize,
        payload.as_ptr() as usize,
        "the Mat must be a header over the sample"
    );
    // The publisher's loan and the subscriber's payload are two mappings of one shared-memory
    // segment: both addresses lie in mappings of the same /dev/shm file, not on the heap.
    let (a, b) = (shm_file_of(loaned), shm_file_of(payload.as_ptr() as usize));
    assert!(
        a.as_deref().is_some_and(|f| f.starts_with("/dev/shm/")),
        "loan not in shared memory: {a:?}"
    );
    assert_eq!(a, b, "the received frame must be the published segment, not a copy");
    drop(mat);
}

/// The file backing the mapping that contains `addr` (from /proc/self/maps).
fn shm_file_of(addr: usize) -> Option<String> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    maps.lines().find_map(|line| {
        let mut f = line.split_whitespace();
        let (lo, hi) = f.next()?.split_once('-')?;
        let (lo, hi) = (usize::from_str_radix(lo, 16).ok()?, usize::from_str_radix(hi, 16).ok()?);
        (lo <= addr && addr < hi).then(|| f.nth(4).unwrap_or("").to_string())
    })
}
