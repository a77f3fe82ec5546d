# The two commands of the README. Both install what they need first (scripts/setup.sh).
.PHONY: setup demo characterize characterize-natural test lint bench

# Run directories are never overwritten: each demo gets a fresh, timestamped one.
RUN := data/runs/$(shell date -u +%Y%m%dT%H%M%SZ)

setup:
	@scripts/setup.sh

# The simulated rig is built imperfectly (simulator.as_built), as a real one is: the demo
# calibrates its geometry first, into a copy of config.yaml that every later step uses.
CONFIG := $(RUN)-config.yaml
TESTBED := ./target/release/testbed --config $(CONFIG)

demo: setup
	cargo build --release -p testbed
	mkdir -p data/runs && cp -n config.yaml $(CONFIG)
	$(TESTBED) calibrate rig --simulate --write --out $(RUN)-calibration
	$(TESTBED) run --simulate --mode aruco --time-scale 0.05 --record $(RUN)-pipeline/frames --out $(RUN)-pipeline
	$(TESTBED) map build --from $(RUN)-pipeline --out $(RUN)-natural_map.bin
	$(TESTBED) run --simulate --mode natural --map $(RUN)-natural_map.bin --time-scale 0.05 --out $(RUN)-natural
	$(TESTBED) compare $(RUN)-pipeline $(RUN)-natural --out $(RUN)-compare
	$(TESTBED) run --simulate --direct --in-process --out $(RUN)
	$(TESTBED) run --simulate --direct --monte-carlo 50 --out $(RUN)-monte-carlo
	$(TESTBED) diagram --out $(RUN)/rig.svg

# The characterization sweep: 5 stand-offs x 3 turntable angles x 3 arm azimuths x 2
# elevations, 8 frames a station, on the rig calibrated first (under the shipped light);
# characterization.md and its figure in the run directory.
characterize: setup
	cargo build --release -p testbed
	mkdir -p data/runs && cp -n config.yaml $(CONFIG)
	$(TESTBED) calibrate rig --simulate --write --out $(RUN)-calibration
	$(TESTBED) config set run.turntable_deg='[0, 60, 120]' run.light_arm_deg='[20, 50, 80]' \
		run.light_elevation_deg='[12, 30]' run.frames_per_station=8
	$(TESTBED) run --simulate --mode aruco --time-scale 0.05 $(CHARACTERIZE_RECORD) \
		--out $(RUN)-characterization

# The natural path under the same sweep, on a map surveyed by it: the fiducial sweep above with
# its frames recorded (about 0.4 GB), a map built from them, the natural sweep on that map.
characterize-natural: CHARACTERIZE_RECORD = --record $(RUN)-characterization/frames
characterize-natural: characterize
	$(TESTBED) map build --from $(RUN)-characterization --out $(RUN)-characterization_map.bin
	$(TESTBED) run --simulate --mode natural --map $(RUN)-characterization_map.bin \
		--time-scale 0 --out $(RUN)-natural-characterization

test: setup
	cargo test --workspace --locked

# The gates CI runs before the tests: formatting, and clippy over every target (benches too).
lint: setup
	cargo fmt --all -- --check
	cargo clippy --workspace --all-targets --locked -- -D warnings

bench: setup
	cargo bench -p testbed-estimator --bench mekf_update
	cargo bench -p testbed-sim --bench render_frame
	cargo bench -p testbed-vision --bench detect_frame
	cargo build --release -p testbed
	./target/release/testbed bench transport --spin
	./target/release/testbed bench transport
