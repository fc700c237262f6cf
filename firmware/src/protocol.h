/* The device side of the rig protocol: commands, replies, NAKs, the state
 * machine and the resend cache (acquisition/PROTOCOL.md, "Commands"). */
#ifndef PROTOCOL_H
#define PROTOCOL_H

#include <stdint.h>

/* `reset_cause` is MCUSR as found at boot (watchdog and brown-out resets
 * show in STATUS's error flags). */
void protocol_init(uint8_t reset_cause);
/* Finishes commands whose pulses are done and watches for a vanished host. */
void protocol_poll(uint32_t now);
/* The receiver dropped a frame that stalled mid-way. */
void protocol_rx_stalled(uint32_t now);
/* UART_FAULT_* bits seen on the line. */
void protocol_note_line_faults(uint8_t faults);

#endif
