# tiltmpc controller firmware (issue 16).  Targets:
#   host   native build: build/host/tiltmpc-fw-host (pty + plant of drivers/virtual.py)
#   avr    ATmega2560 ELF: build/avr/tiltmpc-fw.elf, size report (avr-size)
#   sim    simavr harness: build/sim/tiltmpc-fw-sim (runs the AVR ELF, UART on a pty)
#   test   C unit tests (build/test/test_core) against the shared vectors in tests/vectors/
#   vectors  regenerate tests/vectors/ from drivers/protocol.py
#   fuzz   libFuzzer + ASan + UBSan harness (clang): build/fuzz/fuzz_rx
#   fuzz-bench  the benchmark run: 2 jobs x 5 million inputs (figures: benchmarks/RESULTS.md)
B        ?= build
CC       ?= cc
CFLAGS   ?= -O2 -g
WARN      = -std=c99 -Wall -Wextra -Wpedantic -Wshadow -Wconversion -Wno-sign-conversion
CORE      = core/tm_proto.c core/tm_ctrl.c
CORE_H    = core/tm_proto.h core/tm_ctrl.h

.PHONY: all host avr sim test vectors fuzz fuzz-bench clean
all: host test

host: $(B)/host/tiltmpc-fw-host
$(B)/host/tiltmpc-fw-host: $(CORE) $(CORE_H) hal/host/main.c sim/plant.c sim/plant.h sim/pty.c sim/pty.h
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS) $(WARN) -Wno-conversion -o $@ $(CORE) hal/host/main.c sim/plant.c sim/pty.c -lm

PYTHON   ?= $(firstword $(abspath $(wildcard ../../.venv/bin/python)) python3)
# the shared vectors in tests/vectors/ are generated from drivers/protocol.py (make vectors;
# tests/test_firmware.py checks they are up to date); the C side's own frames go to
# $(B)/emit.txt for the Python decoder (tests/test_firmware.py)
test: $(B)/test/test_core
	$(B)/test/test_core tests/vectors --emit $(B)/emit.txt
vectors:
	cd ../.. && $(PYTHON) drivers/firmware/tests/gen_vectors.py
$(B)/test/test_core: $(CORE) $(CORE_H) tests/test_core.c
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS) $(WARN) -fsanitize=address,undefined -fno-sanitize-recover=all -o $@ $(CORE) tests/test_core.c

clean:
	rm -rf $(B)

# ---------------------------------------------------------------- AVR (ATmega2560)
AVR_CC    = avr-gcc
AVR_FLAGS = -mmcu=atmega2560 -DF_CPU=16000000UL -O3 -std=c99 -Wall -Wextra -ffunction-sections \
            -fdata-sections -Wl,--gc-sections -g
avr: $(B)/avr/tiltmpc-fw.elf
	avr-size --mcu=atmega2560 -C $< 2>/dev/null || avr-size $<
$(B)/avr/tiltmpc-fw.elf: $(CORE) $(CORE_H) hal/avr/main.c hal/avr/board.h Makefile
	@mkdir -p $(dir $@)
	$(AVR_CC) $(AVR_FLAGS) -o $@ $(CORE) hal/avr/main.c
	avr-objcopy -O ihex -R .eeprom $@ $(B)/avr/tiltmpc-fw.hex

# ---------------------------------------------------------------- simavr harness
SIM_LIBS  = $(shell pkg-config --libs simavr 2>/dev/null || echo -lsimavr) -lm
sim: $(B)/sim/tiltmpc-fw-sim $(B)/avr/tiltmpc-fw.elf
$(B)/sim/tiltmpc-fw-sim: sim/harness.c sim/plant.c sim/plant.h sim/pty.c sim/pty.h core/tm_proto.c hal/avr/board.h
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS) -std=c99 -Wall -Wextra -o $@ sim/harness.c sim/plant.c sim/pty.c core/tm_proto.c $(SIM_LIBS)

# ---------------------------------------------------------------- libFuzzer (clang)
FUZZ_CC   = clang
fuzz: $(B)/fuzz/fuzz_rx
FUZZ_SAN  = -fsanitize=address,undefined -fno-sanitize-recover=all
$(B)/fuzz/fuzz_rx: $(CORE) $(CORE_H) fuzz/fuzz_rx.c fuzz/oracle.c Makefile
	@mkdir -p $(dir $@)
	$(FUZZ_CC) -g -O2 -std=c99 $(FUZZ_SAN) -c -o $(B)/fuzz/oracle.o fuzz/oracle.c
	$(FUZZ_CC) -g -O2 -std=c99 -fsanitize=fuzzer $(FUZZ_SAN) -o $@ $(CORE) fuzz/fuzz_rx.c $(B)/fuzz/oracle.o

# the >= 10 million input benchmark (build/fuzz/report.txt; benchmarks/RESULTS.md "firmware fuzzing")
fuzz-bench: $(B)/fuzz/fuzz_rx
	fuzz/run_fuzz.sh 5000000 2 0
