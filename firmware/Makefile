# Rig controller firmware (ATmega328P, 16 MHz) and its simavr harness.
#
#   make                      firmware: build/firmware.elf and build/firmware.hex, then its size
#   make flash PORT=/dev/ttyACM0   upload through the Arduino bootloader (avrdude)
#   make harness              build/rig-sim: runs the firmware on simavr behind a pty
#   make check                harness + a protocol and timing check from the host side
#   make clean

MCU      ?= atmega328p
F_CPU    ?= 16000000UL
PORT     ?= /dev/ttyACM0
# Uno (Optiboot): 115200; older Nano bootloaders: 57600.
UPLOAD_BAUD ?= 115200
AVRDUDE_PROGRAMMER ?= arduino
# Extra -D settings of src/board.h, e.g. CPPFLAGS_EXTRA='-DPROJECTOR_WIDTH=1280'
CPPFLAGS_EXTRA ?=

BUILD    := build
SOURCES  := $(wildcard src/*.c)
OBJECTS  := $(SOURCES:src/%.c=$(BUILD)/obj/%.o)

AVR_CC      := avr-gcc
AVR_OBJCOPY := avr-objcopy
AVR_SIZE    := avr-size
AVR_CFLAGS  := -mmcu=$(MCU) -DF_CPU=$(F_CPU) $(CPPFLAGS_EXTRA) -Os -std=gnu11 \
               -Wall -Wextra -Werror=implicit-function-declaration \
               -ffunction-sections -fdata-sections -fshort-enums -MMD -MP
AVR_LDFLAGS := -mmcu=$(MCU) -Wl,--gc-sections

HOST_CC      ?= cc
SIMAVR_CFLAGS := $(shell pkg-config --cflags simavr 2>/dev/null || echo -I/usr/include/simavr)
SIMAVR_LIBS   := $(shell pkg-config --libs simavr 2>/dev/null || echo -lsimavr) -lelf
HOST_CFLAGS   := -O2 -std=gnu11 -Wall -Wextra $(SIMAVR_CFLAGS)

.PHONY: all size flash harness check clean

all: $(BUILD)/firmware.hex size

$(BUILD)/obj/%.o: src/%.c | $(BUILD)/obj
	$(AVR_CC) $(AVR_CFLAGS) -c $< -o $@

$(BUILD)/firmware.elf: $(OBJECTS)
	$(AVR_CC) $(AVR_LDFLAGS) $^ -o $@

$(BUILD)/firmware.hex: $(BUILD)/firmware.elf
	$(AVR_OBJCOPY) -O ihex -R .eeprom -R .noinit $< $@

size: $(BUILD)/firmware.elf
	$(AVR_SIZE) --format=avr --mcu=$(MCU) $<

flash: $(BUILD)/firmware.hex
	avrdude -p $(MCU) -c $(AVRDUDE_PROGRAMMER) -P $(PORT) -b $(UPLOAD_BAUD) -D -U flash:w:$<:i

harness: $(BUILD)/rig-sim

$(BUILD)/rig-sim: harness/rig_sim.c | $(BUILD)
	$(HOST_CC) $(HOST_CFLAGS) $< -o $@ $(SIMAVR_LIBS)

check: $(BUILD)/firmware.elf $(BUILD)/rig-sim
	python3 harness/check_rig.py --elf $(BUILD)/firmware.elf --harness $(BUILD)/rig-sim --out $(BUILD)/check

$(BUILD) $(BUILD)/obj:
	mkdir -p $@

clean:
	rm -rf $(BUILD)

-include $(OBJECTS:.o=.d)
