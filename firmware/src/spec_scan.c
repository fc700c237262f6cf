/* Streaming JSON validator for LOAD's pattern spec, with extraction of the
 * top-level integers "n_frames", "projector_width" and "projector_height".
 *
 * It accepts what Python's json.loads accepts from the host (RFC 8259 JSON in
 * strict UTF-8) except NaN/Infinity, object nesting deeper than 32 and keys
 * spelled with escapes, and it needs ~40 bytes of RAM whatever the text's
 * size: a lexer state (inside a string, number or literal) under a parser
 * state (what may come next), with one bit per open container.
 */
#include "spec_scan.h"

#include <stdbool.h>
#include <string.h>
#include <avr/pgmspace.h>

enum expect {
    EXPECT_VALUE,
    EXPECT_VALUE_OR_CLOSE, /* just after '[' */
    EXPECT_KEY,
    EXPECT_KEY_OR_CLOSE,   /* just after '{' */
    EXPECT_COLON,
    EXPECT_COMMA_OR_CLOSE,
    EXPECT_END,            /* the top-level value is complete */
    EXPECT_NOTHING_VALID,  /* a fault was found; the rest is ignored */
};

enum lexeme { LEX_NONE, LEX_STRING, LEX_NUMBER, LEX_LITERAL };

enum number_part {
    NUM_SIGN, NUM_ZERO, NUM_INT, NUM_DOT, NUM_FRAC, NUM_E, NUM_E_SIGN, NUM_EXP,
};

#define KEY_MAX 16
#define NO_FIELD 0xFF

static struct spec_summary summary;
static enum expect expect;
static enum lexeme lexeme;
static uint16_t offset;
static uint8_t depth;
static uint32_t object_bits; /* bit d set: container at depth d+1 is an object */

/* Inside a string. */
static bool string_is_key;
static uint8_t escape_left;    /* 1: after '\', 2..5: hex digits of \u still due */
static uint8_t utf8_left;      /* continuation bytes still due */
static uint8_t utf8_lo, utf8_hi; /* range of the next continuation byte */
static char key[KEY_MAX];
static uint8_t key_len;        /* KEY_MAX + 1: cannot be a field the device reads */

/* Inside a number or literal. */
static enum number_part number_part;
static bool number_is_count;   /* no sign, fraction or exponent, fits 32 bits */
static uint32_t number;
static const char *literal;    /* in flash */
static uint8_t literal_pos;

/* The field whose value is being read, if any. */
static uint8_t pending_field;
static uint8_t value_field;

static const char field_n_frames[] PROGMEM = "n_frames";
static const char field_width[] PROGMEM = "projector_width";
static const char field_height[] PROGMEM = "projector_height";
static const char *const field_names[SPEC_FIELD_COUNT] PROGMEM = {
    field_n_frames, field_width, field_height,
};
static const char literal_true[] PROGMEM = "true";
static const char literal_false[] PROGMEM = "false";
static const char literal_null[] PROGMEM = "null";

void spec_scan_begin(void)
{
    memset(&summary, 0, sizeof summary);
    expect = EXPECT_VALUE;
    lexeme = LEX_NONE;
    offset = 0;
    depth = 0;
    object_bits = 0;
    pending_field = NO_FIELD;
    value_field = NO_FIELD;
}

static void fail(enum spec_verdict verdict)
{
    if (expect == EXPECT_NOTHING_VALID)
        return;
    summary.verdict = verdict;
    summary.error_at = offset;
    expect = EXPECT_NOTHING_VALID;
    lexeme = LEX_NONE;
}

static bool in_object(void)
{
    return depth && (object_bits & (1UL << (depth - 1)));
}

static bool is_top_level_member(void)
{
    return depth == 1 && in_object();
}

static uint8_t field_named(const char *name, uint8_t len)
{
    for (uint8_t f = 0; f < SPEC_FIELD_COUNT; f++) {
        const char *field = (const char *)pgm_read_ptr(&field_names[f]);
        if (strlen_P(field) == len && !strncmp_P(name, field, len))
            return f;
    }
    return NO_FIELD;
}

/* A value starts: remember if it is one the device reads, and refuse a
 * field whose value cannot be a count. */
static void value_begins(bool can_be_count)
{
    value_field = NO_FIELD;
    if (is_top_level_member() && pending_field != NO_FIELD) {
        value_field = pending_field;
        if (!can_be_count) {
            summary.bad_field = (enum spec_field)value_field;
            fail(SPEC_FIELD_TYPE);
        }
    }
    pending_field = NO_FIELD;
}

static void value_ends(void)
{
    lexeme = LEX_NONE;
    expect = depth ? EXPECT_COMMA_OR_CLOSE : EXPECT_END;
}

static void number_ends(void)
{
    if (value_field != NO_FIELD) {
        if (!number_is_count) {
            summary.bad_field = (enum spec_field)value_field;
            fail(SPEC_FIELD_TYPE);
            return;
        }
        summary.present |= 1 << value_field;
        summary.value[value_field] = number;
        value_field = NO_FIELD;
    }
    value_ends();
}

static void open_container(bool object)
{
    if (depth == SPEC_MAX_DEPTH) {
        fail(SPEC_TOO_DEEP);
        return;
    }
    if (depth == 0 && !object) {
        fail(SPEC_NOT_OBJECT);
        return;
    }
    value_begins(false);
    if (expect == EXPECT_NOTHING_VALID)
        return;
    if (object)
        object_bits |= 1UL << depth;
    else
        object_bits &= ~(1UL << depth);
    depth++;
    expect = object ? EXPECT_KEY_OR_CLOSE : EXPECT_VALUE_OR_CLOSE;
}

static void close_container(bool object)
{
    bool may_close = expect == EXPECT_COMMA_OR_CLOSE ||
                     expect == (object ? EXPECT_KEY_OR_CLOSE : EXPECT_VALUE_OR_CLOSE);
    if (!may_close || !depth || in_object() != object) {
        fail(SPEC_SYNTAX);
        return;
    }
    depth--;
    value_ends();
}

static void start_string(bool as_key)
{
    if (!as_key) {
        if (depth == 0) {
            fail(SPEC_NOT_OBJECT);
            return;
        }
        value_begins(false);
        if (expect == EXPECT_NOTHING_VALID)
            return;
    }
    string_is_key = as_key;
    escape_left = 0;
    utf8_left = 0;
    key_len = 0;
    lexeme = LEX_STRING;
}

static void start_number(uint8_t c)
{
    if (depth == 0) {
        fail(SPEC_NOT_OBJECT);
        return;
    }
    value_begins(true);
    if (expect == EXPECT_NOTHING_VALID)
        return;
    lexeme = LEX_NUMBER;
    number = 0;
    number_is_count = c != '-';
    number_part = c == '-' ? NUM_SIGN : c == '0' ? NUM_ZERO : NUM_INT;
    if (c != '-')
        number = c - '0';
}

static void start_literal(uint8_t c)
{
    if (depth == 0) {
        fail(SPEC_NOT_OBJECT);
        return;
    }
    value_begins(false);
    if (expect == EXPECT_NOTHING_VALID)
        return;
    literal = c == 't' ? literal_true : c == 'f' ? literal_false : literal_null;
    literal_pos = 1;
    lexeme = LEX_LITERAL;
}

static void key_ends(void)
{
    pending_field = NO_FIELD;
    if (is_top_level_member() && key_len <= KEY_MAX)
        pending_field = field_named(key, key_len);
    expect = EXPECT_COLON;
    lexeme = LEX_NONE;
}

static bool is_space(uint8_t c)
{
    return c == ' ' || c == '\t' || c == '\n' || c == '\r';
}

static bool is_digit(uint8_t c)
{
    return c >= '0' && c <= '9';
}

static bool is_hex(uint8_t c)
{
    return is_digit(c) || (c >= 'a' && c <= 'f') || (c >= 'A' && c <= 'F');
}

/* A byte between values: punctuation, or the first byte of a value. */
static void structural_byte(uint8_t c)
{
    if (is_space(c))
        return;
    switch (expect) {
    case EXPECT_VALUE:
    case EXPECT_VALUE_OR_CLOSE:
        if (c == '{' || c == '[')
            open_container(c == '{');
        else if (c == ']' && expect == EXPECT_VALUE_OR_CLOSE)
            close_container(false);
        else if (c == '"')
            start_string(false);
        else if (c == '-' || is_digit(c))
            start_number(c);
        else if (c == 't' || c == 'f' || c == 'n')
            start_literal(c);
        else
            fail(SPEC_SYNTAX);
        return;
    case EXPECT_KEY:
    case EXPECT_KEY_OR_CLOSE:
        if (c == '"')
            start_string(true);
        else if (c == '}' && expect == EXPECT_KEY_OR_CLOSE)
            close_container(true);
        else
            fail(SPEC_SYNTAX);
        return;
    case EXPECT_COLON:
        if (c == ':')
            expect = EXPECT_VALUE;
        else
            fail(SPEC_SYNTAX);
        return;
    case EXPECT_COMMA_OR_CLOSE:
        if (c == ',')
            expect = in_object() ? EXPECT_KEY : EXPECT_VALUE;
        else if (c == '}' || c == ']')
            close_container(c == '}');
        else
            fail(SPEC_SYNTAX);
        return;
    case EXPECT_END:
        fail(SPEC_SYNTAX);
        return;
    case EXPECT_NOTHING_VALID:
        return;
    }
}

/* Start the UTF-8 sequence led by `c`, with the ranges a well-formed one
 * allows for its second byte (no overlongs, no surrogates, <= U+10FFFF). */
static bool utf8_lead(uint8_t c)
{
    utf8_lo = 0x80;
    utf8_hi = 0xBF;
    if (c >= 0xC2 && c <= 0xDF) {
        utf8_left = 1;
    } else if (c >= 0xE0 && c <= 0xEF) {
        utf8_left = 2;
        if (c == 0xE0)
            utf8_lo = 0xA0;
        if (c == 0xED)
            utf8_hi = 0x9F;
    } else if (c >= 0xF0 && c <= 0xF4) {
        utf8_left = 3;
        if (c == 0xF0)
            utf8_lo = 0x90;
        if (c == 0xF4)
            utf8_hi = 0x8F;
    } else {
        return false;
    }
    return true;
}

static void string_byte(uint8_t c)
{
    if (utf8_left) {
        if (c < utf8_lo || c > utf8_hi) {
            fail(SPEC_SYNTAX);
            return;
        }
        utf8_left--;
        utf8_lo = 0x80;
        utf8_hi = 0xBF;
        return;
    }
    if (escape_left == 1) {
        if (c == 'u')
            escape_left = 5;
        else if (strchr_P(PSTR("\"\\/bfnrt"), c) && c)
            escape_left = 0;
        else
            fail(SPEC_SYNTAX);
        return;
    }
    if (escape_left) {
        if (!is_hex(c)) {
            fail(SPEC_SYNTAX);
            return;
        }
        escape_left = escape_left == 2 ? 0 : escape_left - 1;
        return;
    }
    if (c == '"') {
        if (string_is_key)
            key_ends();
        else
            value_ends();
        return;
    }
    if (c < 0x20) {
        fail(SPEC_SYNTAX); /* control characters must be escaped */
        return;
    }
    if (c >= 0x80) {
        if (!utf8_lead(c))
            fail(SPEC_SYNTAX);
        key_len = KEY_MAX + 1;
        return;
    }
    if (c == '\\') {
        escape_left = 1;
        key_len = KEY_MAX + 1; /* escaped keys are not compared */
        return;
    }
    if (key_len < KEY_MAX)
        key[key_len++] = (char)c;
    else
        key_len = KEY_MAX + 1;
}

static void accumulate_digit(uint8_t c)
{
    if (!number_is_count)
        return;
    uint8_t digit = c - '0';
    if (number > (UINT32_MAX - digit) / 10)
        number_is_count = false; /* too big to be a count */
    else
        number = number * 10 + digit;
}

/* Returns false when `c` is not part of the number (it ends before `c`). */
static bool number_byte(uint8_t c)
{
    switch (number_part) {
    case NUM_SIGN:
        if (!is_digit(c))
            break;
        number_part = c == '0' ? NUM_ZERO : NUM_INT;
        return true;
    case NUM_ZERO:
    case NUM_INT:
        if (is_digit(c) && number_part == NUM_INT) {
            accumulate_digit(c);
            return true;
        }
        if (c == '.') {
            number_part = NUM_DOT;
            number_is_count = false;
            return true;
        }
        if (c == 'e' || c == 'E') {
            number_part = NUM_E;
            number_is_count = false;
            return true;
        }
        return false;
    case NUM_DOT:
        if (!is_digit(c))
            break;
        number_part = NUM_FRAC;
        return true;
    case NUM_FRAC:
        if (is_digit(c))
            return true;
        if (c == 'e' || c == 'E') {
            number_part = NUM_E;
            return true;
        }
        return false;
    case NUM_E:
        if (c == '+' || c == '-') {
            number_part = NUM_E_SIGN;
            return true;
        }
        if (!is_digit(c))
            break;
        number_part = NUM_EXP;
        return true;
    case NUM_E_SIGN:
        if (!is_digit(c))
            break;
        number_part = NUM_EXP;
        return true;
    case NUM_EXP:
        return is_digit(c);
    }
    fail(SPEC_SYNTAX); /* a sign, dot or 'e' with no digit after it */
    return true;
}

static bool number_may_end(void)
{
    return number_part == NUM_ZERO || number_part == NUM_INT ||
           number_part == NUM_FRAC || number_part == NUM_EXP;
}

static void literal_byte(uint8_t c)
{
    if (c != pgm_read_byte(&literal[literal_pos])) {
        fail(SPEC_SYNTAX);
        return;
    }
    literal_pos++;
    if (!pgm_read_byte(&literal[literal_pos]))
        value_ends();
}

void spec_scan_byte(uint8_t c)
{
    if (expect == EXPECT_NOTHING_VALID) {
        offset++;
        return;
    }
    switch (lexeme) {
    case LEX_STRING:
        string_byte(c);
        break;
    case LEX_LITERAL:
        literal_byte(c);
        break;
    case LEX_NUMBER:
        if (number_byte(c))
            break;
        number_ends(); /* `c` follows the number: it is punctuation */
        if (expect != EXPECT_NOTHING_VALID)
            structural_byte(c);
        break;
    case LEX_NONE:
        structural_byte(c);
        break;
    }
    offset++;
}

const struct spec_summary *spec_scan_end(void)
{
    if (offset == 0)
        return &summary; /* no spec text: nothing to check */
    if (lexeme == LEX_NUMBER && number_may_end())
        number_ends();
    if (expect != EXPECT_END)
        fail(SPEC_SYNTAX); /* the text stops before its value is complete */
    return &summary;
}
