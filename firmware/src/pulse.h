/* Timer1 at 2 MHz: trigger pulses timed by output-compare interrupts, and the
 * free-running clock the receive timeouts are measured with. */
#ifndef PULSE_H
#define PULSE_H

#include <stdbool.h>
#include <stdint.h>

#define CLOCK_TICKS_PER_US 2UL
#define CLOCK_TICKS_PER_MS 2000UL

enum pulse_line { PULSE_PROJECTOR, PULSE_CAMERA };

void pulse_init(void);

/* Start `count` pulses of `width_us` on `line`, `gap_us` low between them.
 * Width 1 us .. 2^32-1 us; the edges come from the timer, not from code. */
void pulse_start(enum pulse_line line, uint32_t width_us, uint16_t count, uint16_t gap_us);
bool pulse_busy(void);
/* Pulses whose rising edge went out since the last pulse_start. */
uint16_t pulse_rises(void);
/* Stops the train now, the line goes low; returns the rising edges sent. */
uint16_t pulse_cancel(void);

/* Halts the CPU until the next interrupt if a pulse is running and nothing
 * waits to be read, so each edge interrupt starts from the same state and is
 * late by the same few cycles (no jitter). */
void pulse_idle_while_busy(void);

/* Ticks of 0.5 us since power-up, wrapping every 35.8 minutes; exact as long
 * as it is read at least once per 32.8 ms (the main loop does). */
uint32_t clock_ticks(void);

#endif
