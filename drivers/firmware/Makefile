# tiltmpc controller firmware (issue 16).  Targets:
#   host   native build: build/host/tiltmpc-fw-host (pty + plant of drivers/virtual.py)
#   avr    ATmega2560 ELF: build/avr/tiltmpc-fw.elf, size report (avr-size)
#   sim    simavr harness: build/sim/tiltmpc-fw-sim (runs the AVR ELF, UART on a pty)
#   test   C unit tests (build/test/test_core) against the shared vectors in tests/vectors/
#   fuzz   libFuzzer + ASan + UBSan harness (clang): build/fuzz/fuzz_rx
B        ?= build
CC       ?= cc
CFLAGS   ?= -O2 -g
WARN      = -std=c99 -Wall -Wextra -Wpedantic -Wshadow -Wconversion -Wno-sign-conversion
CORE      = core/tm_proto.c core/tm_ctrl.c
CORE_H    = core/tm_proto.h core/tm_ctrl.h

.PHONY: all host avr sim test fuzz clean
all: host test

host: $(B)/host/tiltmpc-fw-host
$(B)/host/tiltmpc-fw-host: $(CORE) $(CORE_H) hal/host/main.c sim/plant.c sim/plant.h
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS) $(WARN) -Wno-conversion -o $@ $(CORE) hal/host/main.c sim/plant.c -lm

PYTHON   ?= $(firstword $(abspath $(wildcard ../../.venv/bin/python)) python3)
# vectors are generated from drivers/protocol.py at every run (one source of truth); the C
# side's own frames go to $(B)/emit.txt for the Python decoder (tests/test_firmware.py)
test: $(B)/test/test_core
	cd ../.. && $(PYTHON) drivers/firmware/tests/gen_vectors.py drivers/firmware/$(B)/vectors
	$(B)/test/test_core $(B)/vectors --emit $(B)/emit.txt
$(B)/test/test_core: $(CORE) $(CORE_H) tests/test_core.c
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS) $(WARN) -fsanitize=address,undefined -fno-sanitize-recover=all -o $@ $(CORE) tests/test_core.c

clean:
	rm -rf $(B)
