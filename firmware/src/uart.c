/* UART0 driver: the receive interrupt fills a ring that the main loop drains,
 * so a byte is never lost while the main loop sends a reply or scans a spec;
 * transmit polls the data register, as replies are short (at most ~60 bytes,
 * about 5 ms on the wire).
 */
#include "uart.h"

#include <avr/interrupt.h>
#include <avr/io.h>

#include "board.h"

/* Power of two, so the indices wrap with a mask. 64 bytes cover 5.5 ms of
 * line time, longer than the main loop ever looks away. */
#define RX_RING_SIZE 64
#define RX_RING_MASK (RX_RING_SIZE - 1)

static volatile uint8_t rx_ring[RX_RING_SIZE];
/* One writer each (head: the interrupt, tail: the main loop), single-byte
 * indices: no lock is needed to share them. */
static volatile uint8_t rx_head;
static volatile uint8_t rx_tail;
static volatile uint8_t rx_faults;

void uart_init(void)
{
    /* U2X halves the divider's rounding error: UBRR 16 gives 117647 baud at
     * 16 MHz (+2.1 %), the setting every Uno/Nano uses at 115200. */
    const uint16_t ubrr = (uint16_t)((F_CPU + UART_BAUD * 4) / (UART_BAUD * 8) - 1);
    UCSR0A = _BV(U2X0); /* before UBRR: a simulator may latch the rate on the UBRR write */
    UBRR0H = (uint8_t)(ubrr >> 8);
    UBRR0L = (uint8_t)ubrr;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

ISR(USART_RX_vect)
{
    /* Status must be read before the data register, which pops it. */
    uint8_t status = UCSR0A;
    uint8_t byte = UDR0;
    if (status & _BV(DOR0))
        rx_faults |= UART_FAULT_OVERRUN;
    if (status & _BV(FE0))
        rx_faults |= UART_FAULT_FRAMING; /* kept: the frame CRC decides */
    uint8_t next = (rx_head + 1) & RX_RING_MASK;
    if (next == rx_tail) {
        rx_faults |= UART_FAULT_OVERRUN;
        return;
    }
    rx_ring[rx_head] = byte;
    rx_head = next;
}

bool uart_rx_pending(void)
{
    return rx_head != rx_tail;
}

bool uart_read(uint8_t *byte)
{
    uint8_t tail = rx_tail;
    if (tail == rx_head)
        return false;
    *byte = rx_ring[tail];
    rx_tail = (tail + 1) & RX_RING_MASK;
    return true;
}

void uart_write(uint8_t byte)
{
    while (!(UCSR0A & _BV(UDRE0)))
        ;
    UDR0 = byte;
}

uint8_t uart_take_faults(void)
{
    uint8_t sreg = SREG;
    cli();
    uint8_t faults = rx_faults;
    rx_faults = 0;
    SREG = sreg;
    return faults;
}
