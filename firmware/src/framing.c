/* Frame receiver and sender: finds frames in a byte stream that may carry
 * garbage, and resynchronises the way PROTOCOL.md says (drop one byte after a
 * bad SOF, LEN or CRC, and scan again from the next byte).
 *
 * The host's decoder keeps every byte and rescans them all. 2 KB of RAM does
 * not allow that for a 1024-byte payload, so a candidate frame's first
 * HELD_SIZE bytes and its last TAIL_SIZE bytes are kept; a failed candidate
 * no longer than HELD_SIZE is rescanned exactly as the host would, a longer
 * one from its last TAIL_SIZE bytes (which hold any short command that was
 * swallowed by a false header); frames lost in between are recovered by the
 * host's retry.
 */
#include "framing.h"

#include <string.h>
#include <util/crc16.h>

#include "board.h"
#include "pulse.h"
#include "uart.h"

#define HELD_SIZE (FRAME_HEADER_SIZE + FRAME_HELD_PAYLOAD + FRAME_CRC_SIZE)
#define TAIL_SIZE 16
#define REPLAY_SIZE HELD_SIZE

enum rx_state { RX_HUNT, RX_HEADER, RX_BODY };

struct framing_stats framing_stats;

static enum rx_state rx_state = RX_HUNT;
static uint8_t held[HELD_SIZE];
static uint16_t candidate_bytes; /* of the current candidate, SOF included */
static uint16_t candidate_total; /* its length once the header is known */
static uint16_t running_crc;
static uint16_t received_crc; /* the candidate's last two bytes, little-endian */
static uint32_t last_byte_at;

static uint8_t tail[TAIL_SIZE]; /* ring: the bytes after the first HELD_SIZE */
static uint8_t tail_next;

/* Bytes to scan again before new ones from the line. */
static uint8_t replay[REPLAY_SIZE];
static uint8_t replay_len, replay_pos;

static uint16_t crc_update(uint16_t crc, uint8_t byte)
{
    return _crc_xmodem_update(crc, byte); /* poly 0x1021, MSB first; init 0xFFFF makes it CCITT-FALSE */
}

static void count_garbage(uint16_t bytes)
{
    uint16_t sum = framing_stats.garbage_bytes + bytes;
    framing_stats.garbage_bytes = sum < bytes ? 0xFFFF : sum;
}

/* Abandon the candidate frame and queue its bytes after the SOF for
 * rescanning, ahead of any bytes still waiting from an earlier rescan. */
static void resync(void)
{
    uint8_t keep = replay_len - replay_pos;
    const uint8_t *from;
    uint8_t n;
    if (candidate_bytes <= HELD_SIZE) {
        from = held + 1;
        n = (uint8_t)(candidate_bytes - 1);
    } else {
        uint16_t beyond = candidate_bytes - HELD_SIZE;
        n = beyond < TAIL_SIZE ? (uint8_t)beyond : TAIL_SIZE;
        /* Unroll the ring, oldest first, into the front of held (no longer needed). */
        for (uint8_t i = 0; i < n; i++)
            held[i] = tail[(uint8_t)(tail_next + TAIL_SIZE - n + i) % TAIL_SIZE];
        from = held;
        count_garbage(candidate_bytes - n - 1);
    }
    if ((uint16_t)n + keep > REPLAY_SIZE)
        keep = REPLAY_SIZE - n; /* cannot happen (a long candidate drains the replay); stay in bounds anyway */
    memmove(replay + n, replay + replay_pos, keep);
    memcpy(replay, from, n);
    replay_len = n + keep;
    replay_pos = 0;
    count_garbage(1); /* the SOF that started it */
    rx_state = RX_HUNT;
}

static void keep_byte(uint8_t byte)
{
    if (candidate_bytes < HELD_SIZE) {
        held[candidate_bytes] = byte;
    } else {
        tail[tail_next] = byte;
        tail_next = (tail_next + 1) % TAIL_SIZE;
    }
    candidate_bytes++;
}

static void begin_candidate(void)
{
    held[0] = FRAME_SOF;
    candidate_bytes = 1;
    tail_next = 0;
    running_crc = 0xFFFF;
    rx_state = RX_HEADER;
}

static void header_complete(void)
{
    uint16_t len = held[3] | ((uint16_t)held[4] << 8);
    if (len > FRAME_MAX_PAYLOAD) {
        resync();
        return;
    }
    candidate_total = FRAME_HEADER_SIZE + len + FRAME_CRC_SIZE;
    rx_state = RX_BODY;
    frame_payload_begin(held[2]);
}

static void body_complete(void)
{
    uint16_t len = candidate_total - FRAME_HEADER_SIZE - FRAME_CRC_SIZE;
    uint16_t crc = received_crc;
    if (crc != running_crc) {
        if (framing_stats.crc_errors != 0xFFFF)
            framing_stats.crc_errors++;
        uint8_t seq = held[1], code = held[2];
        resync();
        frame_corrupted(seq, code);
        return;
    }
    struct frame frame = {
        .seq = held[1],
        .code = held[2],
        .len = len,
        .crc = crc,
        .payload = len <= FRAME_HELD_PAYLOAD ? held + FRAME_HEADER_SIZE : NULL,
    };
    rx_state = RX_HUNT;
    frame_received(&frame);
}

static void scan_byte(uint8_t byte)
{
    switch (rx_state) {
    case RX_HUNT:
        if (byte == FRAME_SOF)
            begin_candidate();
        else
            count_garbage(1);
        return;
    case RX_HEADER:
        keep_byte(byte);
        running_crc = crc_update(running_crc, byte);
        if (candidate_bytes == FRAME_HEADER_SIZE)
            header_complete();
        return;
    case RX_BODY:
        keep_byte(byte);
        if (candidate_bytes <= candidate_total - FRAME_CRC_SIZE) {
            running_crc = crc_update(running_crc, byte);
            frame_payload_byte(byte);
        } else {
            received_crc = (received_crc >> 8) | ((uint16_t)byte << 8);
        }
        if (candidate_bytes == candidate_total)
            body_complete();
        return;
    }
}

void framing_feed(uint8_t byte, uint32_t now)
{
    last_byte_at = now;
    scan_byte(byte);
    /* Rescanning may start new candidates that fail and queue rescans of
     * their own; each pass consumes at least one byte, so this ends. */
    while (replay_pos < replay_len)
        scan_byte(replay[replay_pos++]);
}

bool framing_check_timeout(uint32_t now)
{
    if (rx_state == RX_HUNT)
        return false;
    if (now - last_byte_at < RX_TIMEOUT_MS * CLOCK_TICKS_PER_MS)
        return false;
    if (framing_stats.timeouts != 0xFFFF)
        framing_stats.timeouts++;
    resync();
    while (replay_pos < replay_len)
        scan_byte(replay[replay_pos++]);
    /* What the rescan leaves incomplete is as stale as what it replaced. */
    if (rx_state != RX_HUNT)
        last_byte_at = now;
    return true;
}

static uint16_t send_byte(uint16_t crc, uint8_t byte)
{
    uart_write(byte);
    return crc_update(crc, byte);
}

void frame_send(uint8_t seq, uint8_t code, const uint8_t *payload, uint16_t len)
{
    uint16_t crc = 0xFFFF;
    uart_write(FRAME_SOF);
    crc = send_byte(crc, seq);
    crc = send_byte(crc, code);
    crc = send_byte(crc, (uint8_t)len);
    crc = send_byte(crc, (uint8_t)(len >> 8));
    for (uint16_t i = 0; i < len; i++)
        crc = send_byte(crc, payload[i]);
    uart_write((uint8_t)crc);
    uart_write((uint8_t)(crc >> 8));
}
