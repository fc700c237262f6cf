/* Frames of the rig protocol on the wire: SOF, SEQ, CODE, LEN (LE), PAYLOAD,
 * CRC-16/CCITT-FALSE (LE) over SEQ..PAYLOAD. See acquisition/PROTOCOL.md. */
#ifndef FRAMING_H
#define FRAMING_H

#include <stdbool.h>
#include <stdint.h>

#define FRAME_SOF 0xA5
#define FRAME_MAX_PAYLOAD 1024
#define FRAME_HEADER_SIZE 5
#define FRAME_CRC_SIZE 2
/* Payloads up to this long are kept whole; longer ones only stream past. */
#define FRAME_HELD_PAYLOAD 17

struct frame {
    uint8_t seq;
    uint8_t code;
    uint16_t len;
    uint16_t crc;
    /* The payload when len <= FRAME_HELD_PAYLOAD, else NULL: a long payload
     * has been seen byte by byte through frame_payload_byte only. */
    const uint8_t *payload;
};

/* Receive side. framing_feed takes each byte off the line; valid frames come
 * out through the three callbacks below, which the protocol layer defines. */
void framing_feed(uint8_t byte, uint32_t now);
/* Drops a frame left incomplete for RX_TIMEOUT_MS; true if it just did. */
bool framing_check_timeout(uint32_t now);

/* A header with a plausible LEN arrived: its payload bytes follow. */
void frame_payload_begin(uint8_t code);
void frame_payload_byte(uint8_t byte);
/* The frame's CRC matched. */
void frame_received(const struct frame *frame);
/* A complete frame failed its CRC; its bytes are being rescanned. */
void frame_corrupted(uint8_t seq, uint8_t code);

/* Counters since power-up, for STATUS's error flags. */
struct framing_stats {
    uint16_t garbage_bytes;
    uint16_t crc_errors;
    uint16_t timeouts;
};
extern struct framing_stats framing_stats;

/* Send side. */
void frame_send(uint8_t seq, uint8_t code, const uint8_t *payload, uint16_t len);

#endif
