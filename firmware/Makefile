# firmware/Makefile - host builds of the portable core.
#   make test       C unit tests (gcc -Wall -Wextra -Werror), incl. the shared test vectors
#   make emulator   build/tactoflow-emu: the core driven by a simulated ADC
#   make vectors    regenerate test_vectors/*.hex (only when the protocol changes)
ifeq ($(origin CC),default)
CC = gcc
endif
CFLAGS ?= -std=c99 -O2 -g -Wall -Wextra -Werror -Wshadow -Wstrict-prototypes
CPPFLAGS += -Icore
BUILD := build
CORE_SRC := core/tf_proto.c core/tf_ring.c core/tf_core.c
CORE_HDR := core/hal.h core/tf_proto.h core/tf_ring.h core/tf_core.h
VECTORS := $(sort $(wildcard test_vectors/*.hex))

.PHONY: all test emulator vectors clean
all: test emulator

$(BUILD):
	mkdir -p $(BUILD)

$(BUILD)/test_core: test/test_core.c test/tf_test.h $(CORE_SRC) $(CORE_HDR) | $(BUILD)
	$(CC) $(CPPFLAGS) -Itest $(CFLAGS) -o $@ test/test_core.c $(CORE_SRC)

test: $(BUILD)/test_core
	./$(BUILD)/test_core $(VECTORS)

$(BUILD)/tactoflow-emu: emulator/tf_emu.c $(CORE_SRC) $(CORE_HDR) | $(BUILD)
	$(CC) $(CPPFLAGS) $(CFLAGS) -o $@ emulator/tf_emu.c $(CORE_SRC) -lm

emulator: $(BUILD)/tactoflow-emu

$(BUILD)/gen_vectors: tools/gen_vectors.c $(CORE_SRC) $(CORE_HDR) | $(BUILD)
	$(CC) $(CPPFLAGS) $(CFLAGS) -o $@ tools/gen_vectors.c $(CORE_SRC)

vectors: $(BUILD)/gen_vectors
	rm -f test_vectors/*.hex
	./$(BUILD)/gen_vectors test_vectors

clean:
	rm -rf $(BUILD)
