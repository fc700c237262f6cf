/* Board wiring and tunable constants of the rig controller (ATmega328P, 16 MHz).
 *
 * Every number here can be overridden from the make command line, e.g.
 * `make CPPFLAGS_EXTRA='-DPROJECTOR_WIDTH=1280 -DPROJECTOR_HEIGHT=800'`.
 */
#ifndef BOARD_H
#define BOARD_H

#include <avr/io.h>

/* Trigger outputs, both on port B, both active high, idle low.
 * PB0 = Arduino D8: projector pattern-advance (one rising edge = one step).
 * PB1 = Arduino D9: camera exposure (high for exactly the exposure). */
#define PROJECTOR_BIT PB0
#define CAMERA_BIT    PB1

/* What HELLO_OK reports, and what a LOADed spec must agree with. */
#ifndef PROJECTOR_WIDTH
#define PROJECTOR_WIDTH 1024
#endif
#ifndef PROJECTOR_HEIGHT
#define PROJECTOR_HEIGHT 768
#endif
#define FIRMWARE_NAME "facescan-avr"
#define PROTOCOL_VERSION 1

/* Projector advance pulse: high time and the low time before the next one. */
#ifndef PROJECTOR_PULSE_US
#define PROJECTOR_PULSE_US 100
#endif
#ifndef PROJECTOR_GAP_US
#define PROJECTOR_GAP_US 100
#endif

/* A frame whose next byte is this late is dropped and its bytes rescanned. */
#ifndef RX_TIMEOUT_MS
#define RX_TIMEOUT_MS 50
#endif
/* After such a stall, this long without a valid frame means the host is gone:
 * the projector is blanked and the device returns to IDLE. It must exceed the
 * host's reply timeout plus its longest exposure, or a retried command would
 * find the pattern set forgotten. */
#ifndef HOST_LOST_MS
#define HOST_LOST_MS 5000
#endif

#define UART_BAUD 115200UL

#endif
