/* UART0 at 115200 8N1: interrupt-driven receive into a ring, blocking transmit. */
#ifndef UART_H
#define UART_H

#include <stdbool.h>
#include <stdint.h>

void uart_init(void);
/* Takes the oldest received byte; false when none is waiting. */
bool uart_read(uint8_t *byte);
bool uart_rx_pending(void);
void uart_write(uint8_t byte);

/* Line faults seen by the receive interrupt since the last call, as
 * UART_FAULT_* bits; reading clears them. */
#define UART_FAULT_OVERRUN 0x01
#define UART_FAULT_FRAMING 0x02
uint8_t uart_take_faults(void);

#endif
