/* Streaming check of the pattern spec JSON carried by LOAD: validates it one
 * byte at a time and keeps only the few top-level numbers the device uses,
 * never the text itself. */
#ifndef SPEC_SCAN_H
#define SPEC_SCAN_H

#include <stdint.h>

enum spec_verdict {
    SPEC_OK,
    SPEC_SYNTAX,     /* not JSON, or not UTF-8 */
    SPEC_TOO_DEEP,   /* nested deeper than SPEC_MAX_DEPTH */
    SPEC_NOT_OBJECT, /* valid JSON, but not an object */
    SPEC_FIELD_TYPE, /* a field the device reads is not a non-negative integer */
};

#define SPEC_MAX_DEPTH 32

enum spec_field { SPEC_N_FRAMES, SPEC_PROJECTOR_WIDTH, SPEC_PROJECTOR_HEIGHT, SPEC_FIELD_COUNT };

struct spec_summary {
    enum spec_verdict verdict;
    uint16_t error_at;       /* byte offset in the JSON of the first fault */
    enum spec_field bad_field; /* with SPEC_FIELD_TYPE */
    uint8_t present;         /* bit per spec_field */
    uint32_t value[SPEC_FIELD_COUNT];
};

void spec_scan_begin(void);
void spec_scan_byte(uint8_t byte);
/* Call after the last byte; an empty text is accepted as an empty spec. */
const struct spec_summary *spec_scan_end(void);

#endif
