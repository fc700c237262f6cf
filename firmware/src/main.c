/* Entry point of the rig controller firmware: sets up the UART, Timer1 and
 * the watchdog, then loops feeding received bytes to the frame receiver and
 * letting the protocol finish timed commands. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>

#include "framing.h"
#include "protocol.h"
#include "pulse.h"
#include "uart.h"

/* MCUSR as found at reset; .noinit so the C runtime does not zero it. */
static uint8_t reset_cause __attribute__((section(".noinit")));

/* Runs before main, as early as C can: after a watchdog reset the watchdog
 * stays armed at its shortest period and would reset the part again before
 * main got to it. (A bootloader that clears MCUSR itself, as Optiboot does,
 * hides the cause; the firmware then reports no watchdog reset.) */
void take_reset_cause(void) __attribute__((naked, used, section(".init3")));
void take_reset_cause(void)
{
    reset_cause = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

/* The longest the main loop ever looks away is one reply (~6 ms) or one
 * idle sleep during a pulse (< 33 ms, the timer's turn): 500 ms is slack
 * enough to never fire on a working device. */
#define WATCHDOG_PERIOD WDTO_500MS

static void take_received_bytes(void)
{
    uint8_t byte;
    while (uart_read(&byte)) {
        wdt_reset();
        framing_feed(byte, clock_ticks());
    }
}

int main(void)
{
    pulse_init();
    uart_init();
    protocol_init(reset_cause);
    sei();
    wdt_enable(WATCHDOG_PERIOD);

    for (;;) {
        wdt_reset();
        take_received_bytes();
        protocol_note_line_faults(uart_take_faults());
        uint32_t now = clock_ticks();
        if (framing_check_timeout(now))
            protocol_rx_stalled(now);
        protocol_poll(now);
        pulse_idle_while_busy();
    }
}
