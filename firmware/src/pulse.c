/* Trigger pulse generator on Timer1, and the tick clock read off the same timer.
 *
 * Timer1 runs free at F_CPU/8 = 2 MHz (0.5 us ticks). A pulse rises on an
 * OCR1A compare match and falls on an OCR1B compare match; both are set
 * before the pulse starts, so its width is the difference of two compare
 * values and does not depend on how fast any code runs. The compare
 * interrupts move the pin with one sbi/cbi as their very first instruction
 * (hand-written, below), both taking the same path, so rise and fall are
 * equally late and the width comes out exact; the CPU idle-sleeps during a
 * pulse, so no instruction in progress stretches that latency either.
 *
 * A pulse longer than the timer's 32.8 ms turn is carried by intermediate
 * OCR1B matches that only count down; the last one arms the fall. Which edge
 * an interrupt may make is said by bits in GPIOR0, because sbic/sbi/cbi reach
 * it without touching a register or SREG: the edge needs no prologue.
 */
#include "pulse.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <util/atomic.h>

#include "board.h"
#include "uart.h"

/* GPIOR0: what the next compare interrupts may do. */
#define ARM_CAMERA_RISE    0
#define ARM_CAMERA_FALL    1
#define ARM_PROJECTOR_RISE 2
#define ARM_PROJECTOR_FALL 3
#define PULSE_RISEN        4 /* the current pulse is high */

/* The first edge is this far ahead of the code that schedules it. */
#define LEAD_TICKS 64
/* Pulses at least this long go through intermediate compare matches. */
#define LONG_PULSE_US 16384UL
#define FIRST_STEP_US 8192UL
#define TURN_US 32768UL /* one full turn of the 16-bit timer */
/* An intermediate match never leaves less than this to the final one, so the
 * interrupt always has time to program it before it is due. */
#define MARGIN_US 64UL

static volatile bool busy;
static volatile uint16_t falls;
static uint16_t pulses_after_this;
static uint16_t train_gap_ticks;
static uint32_t train_width_us;
static uint32_t long_pulse_left_us; /* after the pending intermediate match */
static uint8_t rise_bit, fall_bit;  /* GPIOR0 masks of the line in use */
static uint16_t clock_high;

void pulse_init(void)
{
    PORTB &= ~(_BV(PROJECTOR_BIT) | _BV(CAMERA_BIT));
    DDRB |= _BV(PROJECTOR_BIT) | _BV(CAMERA_BIT);
    GPIOR0 = 0;
    TCCR1A = 0; /* normal mode, compare outputs disconnected: the ISRs drive the pins */
    TCCR1B = _BV(CS11); /* clk/8 */
    set_sleep_mode(SLEEP_MODE_IDLE);
}

/* Program the falling edge of a pulse that rises at tick `rise`; returns the
 * GPIOR0 bit to arm now (0 when intermediate matches come first). */
static uint8_t schedule_fall(uint16_t rise, uint32_t width_us)
{
    if (width_us < LONG_PULSE_US) {
        OCR1B = rise + (uint16_t)(width_us * CLOCK_TICKS_PER_US);
        long_pulse_left_us = 0;
        TIFR1 = _BV(OCF1B);
        return fall_bit;
    }
    OCR1B = rise + (uint16_t)(FIRST_STEP_US * CLOCK_TICKS_PER_US);
    long_pulse_left_us = width_us - FIRST_STEP_US;
    TIFR1 = _BV(OCF1B);
    return 0;
}

static void schedule_pulse(uint16_t rise)
{
    OCR1A = rise;
    TIFR1 = _BV(OCF1A);
    uint8_t armed_fall = schedule_fall(rise, train_width_us);
    GPIOR0 = rise_bit | armed_fall;
}

void pulse_start(enum pulse_line line, uint32_t width_us, uint16_t count, uint16_t gap_us)
{
    if (!count || !width_us)
        return;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        if (line == PULSE_CAMERA) {
            rise_bit = _BV(ARM_CAMERA_RISE);
            fall_bit = _BV(ARM_CAMERA_FALL);
        } else {
            rise_bit = _BV(ARM_PROJECTOR_RISE);
            fall_bit = _BV(ARM_PROJECTOR_FALL);
        }
        train_width_us = width_us;
        train_gap_ticks = (uint16_t)(gap_us * CLOCK_TICKS_PER_US);
        pulses_after_this = count - 1;
        falls = 0;
        busy = true;
        schedule_pulse(TCNT1 + LEAD_TICKS);
        TIMSK1 |= _BV(OCIE1A) | _BV(OCIE1B);
    }
}

bool pulse_busy(void)
{
    return busy;
}

uint16_t pulse_rises(void)
{
    uint16_t n;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        n = falls + ((GPIOR0 & _BV(PULSE_RISEN)) ? 1 : 0);
    }
    return n;
}

uint16_t pulse_cancel(void)
{
    uint16_t rises;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        rises = falls + ((GPIOR0 & _BV(PULSE_RISEN)) ? 1 : 0);
        TIMSK1 &= ~(_BV(OCIE1A) | _BV(OCIE1B));
        GPIOR0 = 0;
        PORTB &= ~(_BV(PROJECTOR_BIT) | _BV(CAMERA_BIT));
        busy = false;
    }
    return rises;
}

void pulse_idle_while_busy(void)
{
    cli();
    /* Once a pulse is up, OCR1A's match (every turn) is of no use, and one
     * coinciding with the fall (widths that are multiples of 32768 us) would
     * delay it by the length of the rise interrupt. A train re-enables it
     * for its next rise. */
    if (GPIOR0 & _BV(PULSE_RISEN))
        TIMSK1 &= ~_BV(OCIE1A);
    if (busy && !uart_rx_pending()) {
        sleep_enable();
        sei(); /* sei lets exactly one more instruction run: the sleep */
        sleep_cpu();
        sleep_disable();
    }
    sei();
}

/* Rising edge: nothing but bit tests and bit sets, so there is no prologue. */
ISR(TIMER1_COMPA_vect, ISR_NAKED)
{
    __asm__ __volatile__(
        "sbic %[gpior], %[rise_cam]\n\t"
        "sbi  %[port], %[cam]\n\t"
        "sbic %[gpior], %[rise_prj]\n\t"
        "sbi  %[port], %[prj]\n\t"
        "sbic %[gpior], %[rise_cam]\n\t"
        "sbi  %[gpior], %[risen]\n\t"
        "sbic %[gpior], %[rise_prj]\n\t"
        "sbi  %[gpior], %[risen]\n\t"
        "cbi  %[gpior], %[rise_cam]\n\t"
        "cbi  %[gpior], %[rise_prj]\n\t"
        "reti\n\t"
        :
        : [gpior] "I"(_SFR_IO_ADDR(GPIOR0)), [port] "I"(_SFR_IO_ADDR(PORTB)),
          [cam] "I"(CAMERA_BIT), [prj] "I"(PROJECTOR_BIT),
          [rise_cam] "I"(ARM_CAMERA_RISE), [rise_prj] "I"(ARM_PROJECTOR_RISE),
          [risen] "I"(PULSE_RISEN));
}

/* Falling edge: the same instruction path as the rise, then the bookkeeping
 * in C (pulse_fall_bookkeeping) with a normal interrupt prologue. */
ISR(TIMER1_COMPB_vect, ISR_NAKED)
{
    __asm__ __volatile__(
        "sbic %[gpior], %[fall_cam]\n\t"
        "cbi  %[port], %[cam]\n\t"
        "sbic %[gpior], %[fall_prj]\n\t"
        "cbi  %[port], %[prj]\n\t"
        "jmp  __vector_pulse_fall_bookkeeping\n\t"
        :
        : [gpior] "I"(_SFR_IO_ADDR(GPIOR0)), [port] "I"(_SFR_IO_ADDR(PORTB)),
          [cam] "I"(CAMERA_BIT), [prj] "I"(PROJECTOR_BIT),
          [fall_cam] "I"(ARM_CAMERA_FALL), [fall_prj] "I"(ARM_PROJECTOR_FALL));
}

static void end_pulse(void)
{
    falls++;
    if (pulses_after_this) {
        pulses_after_this--;
        schedule_pulse(OCR1B + train_gap_ticks);
        TIMSK1 |= _BV(OCIE1A);
        return;
    }
    GPIOR0 = 0;
    TIMSK1 &= ~(_BV(OCIE1A) | _BV(OCIE1B));
    busy = false;
}

/* An intermediate match of a long pulse, at tick OCR1B. */
static void step_long_pulse(void)
{
    if (long_pulse_left_us < TURN_US) {
        OCR1B += (uint16_t)(long_pulse_left_us * CLOCK_TICKS_PER_US);
        long_pulse_left_us = 0;
        GPIOR0 |= fall_bit;
    } else if (long_pulse_left_us >= TURN_US + MARGIN_US) {
        long_pulse_left_us -= TURN_US; /* OCR1B unchanged: it matches again one turn later */
    } else {
        OCR1B += (uint16_t)(TURN_US / 2 * CLOCK_TICKS_PER_US);
        long_pulse_left_us -= TURN_US / 2;
    }
}

/* Reached by jmp from the COMPB vector, so it must be an interrupt handler
 * itself (saves what it uses, ends in reti); the __vector prefix is what
 * the compiler expects of one. */
void __vector_pulse_fall_bookkeeping(void) __attribute__((signal, used, externally_visible));
void __vector_pulse_fall_bookkeeping(void)
{
    uint8_t armed = GPIOR0;
    if (!(armed & _BV(PULSE_RISEN)))
        return; /* a match left over from before this pulse rose */
    if (armed & fall_bit)
        end_pulse();
    else
        step_long_pulse();
}

uint32_t clock_ticks(void)
{
    uint16_t low;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        low = TCNT1;
        if (TIFR1 & _BV(TOV1)) {
            TIFR1 = _BV(TOV1);
            clock_high++;
            low = TCNT1;
        }
    }
    return ((uint32_t)clock_high << 16) | low;
}
