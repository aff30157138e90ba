# The two set-up commands of the README:
#   make demo   install what is missing, build, generate the synthetic office once, start every
#               daemon replaying it
#   make test   install what is missing, then format check, lints and the whole test suite
CARGO ?= cargo
RELEASE_BIN := target/release

.PHONY: demo test prereqs build stop status bench

prereqs:
	bash deploy/prereqs.sh

build: prereqs
	$(CARGO) build --release --workspace --bins

DEMO_DIR := .evsbox/demo

demo: build
	@test -f $(DEMO_DIR)/office/dataset.json || \
		$(RELEASE_BIN)/evsbox sim --scene office --sessions week1 --duration 20 --out $(DEMO_DIR)/office
	@test -f $(DEMO_DIR)/office.evsmap || \
		$(RELEASE_BIN)/evsbox map build --images $(DEMO_DIR)/office/reference \
			--poses $(DEMO_DIR)/office/reference/poses.csv --out $(DEMO_DIR)/office.evsmap
	@$(RELEASE_BIN)/evsbox stop >/dev/null 2>&1 || true
	$(RELEASE_BIN)/evsbox --config config/demo.toml run --detach
	$(RELEASE_BIN)/evsbox status --wait-alive 20
	@BIN=$(RELEASE_BIN) bash deploy/demo-queries.sh
	@echo
	@echo "All daemons run in the background (logs: /tmp/evsbox-evsbox/run.log)."
	@echo "  $(RELEASE_BIN)/evsbox status          one line per daemon"
	@echo "  $(RELEASE_BIN)/evsbox status --json   the same for monitoring"
	@echo "  make stop                              stop them"

stop:
	$(RELEASE_BIN)/evsbox stop

status:
	$(RELEASE_BIN)/evsbox status

test: prereqs
	bash deploy/test-prereqs.sh
	$(CARGO) fmt --all -- --check
	$(CARGO) build --workspace --bins
	target/debug/evsbox models install xfeat --models-dir .evsbox/models
	$(CARGO) clippy --workspace --all-targets -- -D warnings
	$(CARGO) test --workspace --no-fail-fast

bench: prereqs
	$(CARGO) build --release --workspace --bins
	$(CARGO) bench --workspace
