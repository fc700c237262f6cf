/* Command handling of the rig protocol: what each command does to the device
 * state, its reply or NAK, and the cache that answers a resent command
 * without running it twice.
 *
 * SHOW, TRIGGER, and the blanking done by LOAD and ABORT drive the trigger
 * lines, which takes time: such a command becomes the running job and is
 * answered when its pulses are over (TRIGGER: once the exposure has ended).
 * Meanwhile HELLO and STATUS are answered, ABORT cuts the job short (NAK ABORTED), a
 * resend of the job itself is ignored (its reply is on the way) and anything
 * else gets NAK BUSY.
 *
 * The projector is modelled as a loop of count + 1 slots, the patterns in
 * order then one dark slot, stepped once per advance pulse; SHOW sends the
 * steps from the current slot to the wanted one.
 */
#include "protocol.h"

#include <stdbool.h>
#include <string.h>
#include <avr/io.h>
#include <avr/pgmspace.h>

#include "board.h"
#include "framing.h"
#include "pulse.h"
#include "spec_scan.h"
#include "uart.h"

enum command { CMD_HELLO = 0x01, CMD_LOAD, CMD_SHOW, CMD_TRIGGER, CMD_STATUS, CMD_ABORT };
enum reply { REPLY_NAK = 0x7F, REPLY_ACK = 0x80, REPLY_HELLO_OK = 0x81, REPLY_STATUS_OK = 0x85 };
enum nak {
    NAK_BAD_CRC = 1, NAK_UNKNOWN_COMMAND, NAK_BAD_PAYLOAD, NAK_NOT_LOADED,
    NAK_OUT_OF_RANGE, NAK_BUSY, NAK_VERSION_MISMATCH, NAK_ABORTED,
};
enum state { STATE_IDLE, STATE_LOADED, STATE_SHOWING, STATE_EXPOSING };

/* STATUS error flags, sticky since power-up. */
#define FLAG_WATCHDOG_RESET 0x0001
#define FLAG_BROWNOUT_RESET 0x0002
#define FLAG_UART_OVERRUN   0x0004
#define FLAG_UART_FRAMING   0x0008
#define FLAG_GARBAGE        0x0010
#define FLAG_BAD_CRC        0x0020
#define FLAG_RX_TIMEOUT     0x0040
#define FLAG_HOST_LOST      0x0080

#define BLANK 0xFFFF
#define REPLY_MAX 64

/* What identifies a command for the resend rule: a resend is byte-identical,
 * and the CRC covers every byte but the SOF. */
struct fingerprint {
    uint8_t seq, code;
    uint16_t len, crc;
};

enum job_kind { JOB_SHOW, JOB_TRIGGER, JOB_LOAD, JOB_ABORT, JOB_HOST_LOST };

static struct {
    uint8_t state;
    uint16_t pattern_count; /* 0: nothing loaded */
    uint16_t shown;
    uint16_t projector_slot; /* 0 .. count-1: a pattern; count: dark */
    uint32_t frame_counter;
    uint16_t error_flags;
} device;

static struct {
    bool active;
    enum job_kind kind;
    struct fingerprint command;
    uint16_t arg;           /* SHOW: the pattern; LOAD: the new count */
    uint8_t state_before;   /* TRIGGER: the state to return to */
    bool moves_projector;
} job;

static struct {
    bool valid;
    struct fingerprint command;
    uint8_t code, len;
    uint8_t payload[REPLY_MAX];
} last;

static uint8_t out[REPLY_MAX];
static uint8_t out_len;

static struct {
    bool active;
    uint16_t count;
    uint8_t count_bytes;
} load_stream;

static bool host_watch;
static uint32_t host_deadline;

/* ---------------------------------------------------------------- replies */

static void out_byte(uint8_t b)
{
    if (out_len < REPLY_MAX)
        out[out_len++] = b;
}

static void out_u16(uint16_t v)
{
    out_byte((uint8_t)v);
    out_byte((uint8_t)(v >> 8));
}

static void out_u32(uint32_t v)
{
    out_u16((uint16_t)v);
    out_u16((uint16_t)(v >> 16));
}

static void out_text_P(const char *text)
{
    for (char c; (c = (char)pgm_read_byte(text)); text++)
        out_byte((uint8_t)c);
}

static void out_decimal(uint32_t v)
{
    char digits[10];
    uint8_t n = 0;
    do {
        digits[n++] = (char)('0' + v % 10);
        v /= 10;
    } while (v);
    while (n)
        out_byte((uint8_t)digits[--n]);
}

static void out_hex8(uint8_t v)
{
    static const char hex[] PROGMEM = "0123456789abcdef";
    out_byte(pgm_read_byte(&hex[v >> 4]));
    out_byte(pgm_read_byte(&hex[v & 15]));
}

static void nak_begin(enum nak error)
{
    out_len = 0;
    out_byte(error);
}

/* Send what was built in `out`; with `cache`, it becomes the answer to any
 * resend of `command`. */
static void reply_to(const struct fingerprint *command, uint8_t code, bool cache)
{
    frame_send(command->seq, code, out, out_len);
    if (!cache)
        return;
    last.valid = true;
    last.command = *command;
    last.code = code;
    last.len = out_len;
    memcpy(last.payload, out, out_len);
}

static void ack(const struct fingerprint *command)
{
    out_len = 0;
    out_u32(device.frame_counter);
    reply_to(command, REPLY_ACK, true);
}

static void nak_P(const struct fingerprint *command, enum nak error, const char *message)
{
    nak_begin(error);
    out_text_P(message);
    reply_to(command, REPLY_NAK, true);
}

/* A NAK about a passing condition (busy, cut short, corrupted): not kept, so
 * a resend is judged afresh and the cached answer to the last command stays. */
static void transient_nak_P(const struct fingerprint *command, enum nak error, const char *message)
{
    nak_begin(error);
    out_text_P(message);
    reply_to(command, REPLY_NAK, false);
}

static uint16_t error_flags(void)
{
    uint16_t flags = device.error_flags;
    if (framing_stats.garbage_bytes)
        flags |= FLAG_GARBAGE;
    if (framing_stats.crc_errors)
        flags |= FLAG_BAD_CRC;
    if (framing_stats.timeouts)
        flags |= FLAG_RX_TIMEOUT;
    return flags;
}

/* -------------------------------------------------------------- projector */

static uint32_t projector_slots(void)
{
    return (uint32_t)device.pattern_count + 1;
}

static uint16_t slot_of(uint16_t pattern)
{
    return pattern == BLANK ? device.pattern_count : pattern;
}

static uint16_t steps_to(uint16_t slot)
{
    return (uint16_t)(((uint32_t)slot + projector_slots() - device.projector_slot) % projector_slots());
}

static void projector_stepped(uint16_t steps)
{
    device.projector_slot = (uint16_t)(((uint32_t)device.projector_slot + steps) % projector_slots());
}

static bool projector_lit(void)
{
    return device.pattern_count && device.projector_slot != device.pattern_count;
}

static void start_job(enum job_kind kind, const struct fingerprint *command, uint16_t arg)
{
    job.active = true;
    job.kind = kind;
    job.command = *command;
    job.arg = arg;
    job.moves_projector = kind != JOB_TRIGGER;
}

/* Step the projector to its dark slot as job `kind`; false if already dark. */
static bool start_blanking(enum job_kind kind, const struct fingerprint *command, uint16_t arg)
{
    if (!projector_lit())
        return false;
    pulse_start(PULSE_PROJECTOR, PROJECTOR_PULSE_US, steps_to(device.pattern_count), PROJECTOR_GAP_US);
    start_job(kind, command, arg);
    return true;
}

static void go_idle(void)
{
    device.state = STATE_IDLE;
    device.pattern_count = 0;
    device.projector_slot = 0;
    device.shown = BLANK;
}

/* --------------------------------------------------------------- commands */

static void do_hello(const struct frame *f, const struct fingerprint *fp)
{
    if (f->len != 1) {
        nak_P(fp, NAK_BAD_PAYLOAD, PSTR("HELLO takes one byte, the host protocol version"));
        return;
    }
    if (f->payload[0] != PROTOCOL_VERSION) {
        nak_begin(NAK_VERSION_MISMATCH);
        out_text_P(PSTR("host speaks protocol "));
        out_decimal(f->payload[0]);
        out_text_P(PSTR(", firmware "));
        out_decimal(PROTOCOL_VERSION);
        reply_to(fp, REPLY_NAK, true);
        return;
    }
    out_len = 0;
    out_byte(PROTOCOL_VERSION);
    out_u16(PROJECTOR_WIDTH);
    out_u16(PROJECTOR_HEIGHT);
    out_text_P(PSTR(FIRMWARE_NAME));
    reply_to(fp, REPLY_HELLO_OK, true);
}

static const char field_text_n_frames[] PROGMEM = "n_frames";
static const char field_text_width[] PROGMEM = "projector_width";
static const char field_text_height[] PROGMEM = "projector_height";
static const char *const field_texts[SPEC_FIELD_COUNT] PROGMEM = {
    field_text_n_frames, field_text_width, field_text_height,
};

/* NAKs the spec and returns false if it is unusable for `count` patterns. */
static bool spec_acceptable(const struct spec_summary *spec, uint16_t count, const struct fingerprint *fp)
{
    switch (spec->verdict) {
    case SPEC_OK:
        break;
    case SPEC_SYNTAX:
        nak_begin(NAK_BAD_PAYLOAD);
        out_text_P(PSTR("spec is not valid JSON (byte "));
        out_decimal(spec->error_at);
        out_byte(')');
        reply_to(fp, REPLY_NAK, true);
        return false;
    case SPEC_TOO_DEEP:
        nak_P(fp, NAK_BAD_PAYLOAD, PSTR("spec nested deeper than 32 levels"));
        return false;
    case SPEC_NOT_OBJECT:
        nak_P(fp, NAK_BAD_PAYLOAD, PSTR("spec is not a JSON object"));
        return false;
    case SPEC_FIELD_TYPE:
        nak_begin(NAK_BAD_PAYLOAD);
        out_text_P(PSTR("spec "));
        out_text_P((const char *)pgm_read_ptr(&field_texts[spec->bad_field]));
        out_text_P(PSTR(" is not a count"));
        reply_to(fp, REPLY_NAK, true);
        return false;
    }
    if (!count) {
        nak_P(fp, NAK_BAD_PAYLOAD, PSTR("LOAD of an empty pattern set"));
        return false;
    }
    if ((spec->present & _BV(SPEC_N_FRAMES)) && spec->value[SPEC_N_FRAMES] != count) {
        nak_begin(NAK_BAD_PAYLOAD);
        out_text_P(PSTR("spec has n_frames "));
        out_decimal(spec->value[SPEC_N_FRAMES]);
        out_text_P(PSTR(", LOAD says "));
        out_decimal(count);
        reply_to(fp, REPLY_NAK, true);
        return false;
    }
    uint32_t width = (spec->present & _BV(SPEC_PROJECTOR_WIDTH)) ? spec->value[SPEC_PROJECTOR_WIDTH] : PROJECTOR_WIDTH;
    uint32_t height = (spec->present & _BV(SPEC_PROJECTOR_HEIGHT)) ? spec->value[SPEC_PROJECTOR_HEIGHT] : PROJECTOR_HEIGHT;
    if (width != PROJECTOR_WIDTH || height != PROJECTOR_HEIGHT) {
        nak_begin(NAK_BAD_PAYLOAD);
        out_text_P(PSTR("spec is for "));
        out_decimal(width);
        out_byte('x');
        out_decimal(height);
        out_text_P(PSTR(", projector is "));
        out_decimal(PROJECTOR_WIDTH);
        out_byte('x');
        out_decimal(PROJECTOR_HEIGHT);
        reply_to(fp, REPLY_NAK, true);
        return false;
    }
    return true;
}

static void adopt_pattern_set(uint16_t count)
{
    device.pattern_count = count;
    device.projector_slot = count; /* a newly loaded projector waits on its dark slot */
    device.shown = BLANK;
    device.state = STATE_LOADED;
}

static void do_load(const struct frame *f, const struct fingerprint *fp)
{
    if (f->len < 2 || load_stream.count_bytes < 2) {
        nak_P(fp, NAK_BAD_PAYLOAD, PSTR("LOAD payload lacks the pattern count"));
        return;
    }
    uint16_t count = load_stream.count;
    if (!spec_acceptable(spec_scan_end(), count, fp))
        return;
    /* The old set's pattern must not stay lit under the new set's numbering. */
    if (start_blanking(JOB_LOAD, fp, count))
        return;
    adopt_pattern_set(count);
    ack(fp);
}

static void do_show(const struct frame *f, const struct fingerprint *fp)
{
    if (f->len != 2) {
        nak_P(fp, NAK_BAD_PAYLOAD, PSTR("SHOW takes a u16 pattern index"));
        return;
    }
    uint16_t index = f->payload[0] | ((uint16_t)f->payload[1] << 8);
    if (!device.pattern_count) {
        nak_P(fp, NAK_NOT_LOADED, PSTR("no pattern set loaded"));
        return;
    }
    if (index != BLANK && index >= device.pattern_count) {
        nak_begin(NAK_OUT_OF_RANGE);
        out_text_P(PSTR("pattern "));
        out_decimal(index);
        out_text_P(PSTR(" of a set of "));
        out_decimal(device.pattern_count);
        reply_to(fp, REPLY_NAK, true);
        return;
    }
    uint16_t steps = steps_to(slot_of(index));
    if (steps) {
        pulse_start(PULSE_PROJECTOR, PROJECTOR_PULSE_US, steps, PROJECTOR_GAP_US);
        start_job(JOB_SHOW, fp, index);
        return;
    }
    device.shown = index;
    device.state = STATE_SHOWING;
    ack(fp);
}

static void do_trigger(const struct frame *f, const struct fingerprint *fp)
{
    if (f->len != 4) {
        nak_P(fp, NAK_BAD_PAYLOAD, PSTR("TRIGGER takes a u32 exposure in microseconds"));
        return;
    }
    if (!device.pattern_count) {
        nak_P(fp, NAK_NOT_LOADED, PSTR("no pattern set loaded"));
        return;
    }
    uint32_t exposure_us = f->payload[0] | ((uint32_t)f->payload[1] << 8) |
                           ((uint32_t)f->payload[2] << 16) | ((uint32_t)f->payload[3] << 24);
    if (!exposure_us) {
        nak_P(fp, NAK_BAD_PAYLOAD, PSTR("exposure must be at least 1 us"));
        return;
    }
    job.state_before = device.state;
    device.state = STATE_EXPOSING;
    pulse_start(PULSE_CAMERA, exposure_us, 1, 0);
    start_job(JOB_TRIGGER, fp, 0);
}

static void do_status(const struct frame *f, const struct fingerprint *fp)
{
    if (f->len) {
        nak_P(fp, NAK_BAD_PAYLOAD, PSTR("STATUS takes no payload"));
        return;
    }
    out_len = 0;
    out_byte(device.state);
    out_u16(device.shown);
    out_u32(device.frame_counter);
    out_u16(error_flags());
    reply_to(fp, REPLY_STATUS_OK, true);
}

static void do_abort(const struct frame *f, const struct fingerprint *fp)
{
    if (f->len) {
        nak_P(fp, NAK_BAD_PAYLOAD, PSTR("ABORT takes no payload"));
        return;
    }
    if (start_blanking(JOB_ABORT, fp, 0))
        return;
    go_idle();
    ack(fp);
}

static void do_unknown(const struct frame *f, const struct fingerprint *fp)
{
    nak_begin(NAK_UNKNOWN_COMMAND);
    out_text_P(PSTR("unknown command 0x"));
    out_hex8(f->code);
    reply_to(fp, REPLY_NAK, true);
}

static void execute(const struct frame *f, const struct fingerprint *fp)
{
    switch (f->code) {
    case CMD_HELLO: do_hello(f, fp); break;
    case CMD_LOAD: do_load(f, fp); break;
    case CMD_SHOW: do_show(f, fp); break;
    case CMD_TRIGGER: do_trigger(f, fp); break;
    case CMD_STATUS: do_status(f, fp); break;
    case CMD_ABORT: do_abort(f, fp); break;
    default: do_unknown(f, fp); break;
    }
}

/* ------------------------------------------------------------------- jobs */

/* Stop the running job where it is; the projector slot counts the advance
 * pulses that went out. */
static void cut_job_short(void)
{
    uint16_t rises = pulse_cancel();
    if (job.moves_projector)
        projector_stepped(rises);
    if (job.kind == JOB_TRIGGER)
        device.state = job.state_before;
    job.active = false;
}

static void finish_job(void)
{
    if (job.moves_projector)
        projector_stepped(pulse_rises());
    job.active = false;
    switch (job.kind) {
    case JOB_SHOW:
        device.shown = job.arg;
        device.state = STATE_SHOWING;
        break;
    case JOB_TRIGGER:
        device.frame_counter++;
        device.state = job.state_before;
        break;
    case JOB_LOAD:
        adopt_pattern_set(job.arg);
        break;
    case JOB_ABORT:
    case JOB_HOST_LOST:
        go_idle();
        break;
    }
    if (job.kind != JOB_HOST_LOST)
        ack(&job.command);
}

static bool same_command(const struct fingerprint *a, const struct fingerprint *b)
{
    return a->seq == b->seq && a->code == b->code && a->len == b->len && a->crc == b->crc;
}

static void answer_while_busy(const struct frame *f, const struct fingerprint *fp)
{
    if (same_command(fp, &job.command))
        return; /* a resend of the running command: its reply follows when it is done */
    /* HELLO and STATUS change nothing, so they need not wait: a host that
     * restarts mid-exposure can still shake hands. */
    if (f->code == CMD_STATUS) {
        do_status(f, fp);
        return;
    }
    if (f->code == CMD_HELLO && f->payload) {
        do_hello(f, fp);
        return;
    }
    if (f->code == CMD_ABORT && !f->len) {
        struct fingerprint cut = job.command;
        bool host_waits = job.kind != JOB_HOST_LOST; /* that one blanks for nobody */
        cut_job_short();
        if (host_waits)
            transient_nak_P(&cut, NAK_ABORTED, PSTR("cut short by ABORT"));
        do_abort(f, fp);
        return;
    }
    transient_nak_P(fp, NAK_BUSY, job.kind == JOB_TRIGGER ? PSTR("exposure in progress") : PSTR("projector stepping"));
}

/* --------------------------------------------------------- framing hooks */

void frame_payload_begin(uint8_t code)
{
    load_stream.active = code == CMD_LOAD;
    load_stream.count = 0;
    load_stream.count_bytes = 0;
    if (load_stream.active)
        spec_scan_begin();
}

void frame_payload_byte(uint8_t byte)
{
    if (!load_stream.active)
        return;
    if (load_stream.count_bytes < 2) {
        load_stream.count |= (uint16_t)byte << (8 * load_stream.count_bytes);
        load_stream.count_bytes++;
        return;
    }
    spec_scan_byte(byte);
}

void frame_received(const struct frame *f)
{
    struct fingerprint fp = { f->seq, f->code, f->len, f->crc };
    host_watch = false;
    if (job.active) {
        answer_while_busy(f, &fp);
        return;
    }
    if (last.valid && same_command(&fp, &last.command)) {
        frame_send(fp.seq, last.code, last.payload, last.len);
        return;
    }
    /* Commands whose payload was too long to keep are refused by length. */
    if (!f->payload && f->code != CMD_LOAD) {
        if (f->code >= CMD_HELLO && f->code <= CMD_ABORT)
            nak_P(&fp, NAK_BAD_PAYLOAD, PSTR("payload too long for the command"));
        else
            do_unknown(f, &fp);
        return;
    }
    execute(f, &fp);
}

void frame_corrupted(uint8_t seq, uint8_t code)
{
    /* Only a frame that looks like one of ours is worth a NAK: the host then
     * resends at once instead of waiting out its timeout. A stale SEQ is
     * discarded by the host, so a false alarm costs nothing. */
    if (code < CMD_HELLO || code > CMD_ABORT)
        return;
    struct fingerprint fp = { seq, code, 0, 0 };
    transient_nak_P(&fp, NAK_BAD_CRC, PSTR("frame CRC mismatch"));
}

/* ------------------------------------------------------------------ entry */

void protocol_init(uint8_t reset_cause)
{
    go_idle();
    if (reset_cause & _BV(WDRF))
        device.error_flags |= FLAG_WATCHDOG_RESET;
    if (reset_cause & _BV(BORF))
        device.error_flags |= FLAG_BROWNOUT_RESET;
}

void protocol_note_line_faults(uint8_t faults)
{
    if (faults & UART_FAULT_OVERRUN)
        device.error_flags |= FLAG_UART_OVERRUN;
    if (faults & UART_FAULT_FRAMING)
        device.error_flags |= FLAG_UART_FRAMING;
}

void protocol_rx_stalled(uint32_t now)
{
    host_watch = true;
    host_deadline = now + HOST_LOST_MS * CLOCK_TICKS_PER_MS;
}

/* The host stopped mid-frame and never came back: leave nothing lit. */
static void host_lost(void)
{
    device.error_flags |= FLAG_HOST_LOST;
    if (job.active)
        cut_job_short();
    if (!start_blanking(JOB_HOST_LOST, &job.command, 0))
        go_idle();
}

void protocol_poll(uint32_t now)
{
    if (job.active && !pulse_busy())
        finish_job();
    if (host_watch && (int32_t)(now - host_deadline) >= 0) {
        host_watch = false;
        host_lost();
    }
}
