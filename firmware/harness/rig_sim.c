/* simavr harness for the rig firmware: runs firmware.elf on a simulated
 * ATmega328P at 16 MHz, paced to the wall clock, with UART0 on a
 * pseudo-terminal (its path is the first line on stdout) and every edge of
 * the trigger pins PB0 (projector) and PB1 (camera) logged with its cycle.
 *
 *   rig-sim [--uart-log FILE] FIRMWARE.elf EDGES.csv
 *
 * EDGES.csv:  cycle,pin,level   (cycle at 16 MHz since simulation start)
 * --uart-log: cycle,dir,byte    (dir rx = host to device, tx = device to host)
 *
 * Runs until SIGTERM or SIGINT, then flushes its logs and exits 0.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "avr_ioport.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"

#define CPU_HZ 16000000ULL
/* Host I/O and pacing happen once per simulated millisecond: fine enough
 * for a 64-byte UART FIFO that drains in 6 ms. */
#define SLICE_CYCLES (CPU_HZ / 1000)
#define IO_BUFFER 8192

struct harness;

struct pin_watch {
    struct harness *harness;
    int pin; /* bit of port B */
};

struct harness {
    avr_t *avr;
    struct pin_watch pins[2];
    int pty_master;
    int pty_slave;
    FILE *edges;
    FILE *uart_log;
    avr_irq_t *uart_in;
    int uart_ready; /* the AVR's UART FIFO has room (XON) */
    uint8_t to_avr[IO_BUFFER];
    size_t to_avr_len, to_avr_pos;
    uint8_t to_host[IO_BUFFER];
    size_t to_host_len;
    unsigned long dropped_to_host;
    int pin_level[2];
    struct timespec wall_start;
    avr_cycle_count_t cycle_start;
    avr_cycle_count_t next_slice;
    double worst_lag_s;
    double worst_lag_at_s;     /* simulated time it happened */
    unsigned long late_slices; /* more than 10 ms behind the wall clock */
    uint16_t lowest_sp;        /* for the stack's high-water mark */
};

static volatile sig_atomic_t stop_requested;

static void on_stop_signal(int signal_number)
{
    (void)signal_number;
    stop_requested = 1;
}

static void quiet_logger(avr_t *avr, const int level, const char *format, va_list args)
{
    (void)avr;
    /* stdout carries the pty path for the caller; simavr's notes go to stderr. */
    if (level <= LOG_WARNING)
        vfprintf(stderr, format, args);
}

static void no_sleep(avr_t *avr, avr_cycle_count_t how_long)
{
    (void)avr;
    (void)how_long; /* pacing is done per slice, against the wall clock */
}

static double seconds_between(const struct timespec *a, const struct timespec *b)
{
    return (double)(b->tv_sec - a->tv_sec) + (double)(b->tv_nsec - a->tv_nsec) * 1e-9;
}

/* ------------------------------------------------------------ UART bridge */

static void on_uart_tx(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    struct harness *h = param;
    if (h->uart_log)
        fprintf(h->uart_log, "%llu,tx,%02x\n", (unsigned long long)h->avr->cycle, value & 0xFF);
    if (h->to_host_len < IO_BUFFER)
        h->to_host[h->to_host_len++] = (uint8_t)value;
    else
        h->dropped_to_host++; /* nobody reads the line: a real UART drops too */
}

static void feed_avr(struct harness *h)
{
    while (h->uart_ready && h->to_avr_pos < h->to_avr_len) {
        uint8_t byte = h->to_avr[h->to_avr_pos++];
        if (h->uart_log)
            fprintf(h->uart_log, "%llu,rx,%02x\n", (unsigned long long)h->avr->cycle, byte);
        avr_raise_irq(h->uart_in, byte); /* may raise XOFF, which stops the loop */
    }
}

static void on_uart_xon(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    struct harness *h = param;
    h->uart_ready = 1;
    feed_avr(h);
}

static void on_uart_xoff(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    struct harness *h = param;
    h->uart_ready = 0;
}

static void read_from_host(struct harness *h)
{
    if (h->to_avr_pos < h->to_avr_len)
        return;
    ssize_t n = read(h->pty_master, h->to_avr, sizeof h->to_avr);
    h->to_avr_pos = 0;
    h->to_avr_len = n > 0 ? (size_t)n : 0;
}

static void write_to_host(struct harness *h)
{
    if (!h->to_host_len)
        return;
    ssize_t n = write(h->pty_master, h->to_host, h->to_host_len);
    if (n <= 0)
        return; /* EAGAIN: the pty is full, try next slice */
    memmove(h->to_host, h->to_host + n, h->to_host_len - (size_t)n);
    h->to_host_len -= (size_t)n;
}

/* ------------------------------------------------------------- pin edges */

static void on_pin(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    struct pin_watch *watch = param;
    struct harness *h = watch->harness;
    int pin = watch->pin;
    int level = value ? 1 : 0;
    if (h->pin_level[pin] == level)
        return; /* simavr re-raises unchanged pins on every port write */
    h->pin_level[pin] = level;
    fprintf(h->edges, "%llu,PB%d,%d\n", (unsigned long long)h->avr->cycle, pin, level);
}

/* --------------------------------------------------------------- pacing */

static void pace_to_wall_clock(struct harness *h)
{
    double simulated = (double)(h->avr->cycle - h->cycle_start) / (double)CPU_HZ;
    struct timespec now;
    clock_gettime(CLOCK_MONOTONIC, &now);
    double ahead = simulated - seconds_between(&h->wall_start, &now);
    if (ahead > 0) {
        struct timespec nap = { (time_t)ahead, (long)((ahead - (double)(time_t)ahead) * 1e9) };
        nanosleep(&nap, NULL); /* a signal cuts it short: fine, the loop sees it */
    } else {
        if (-ahead > 0.010)
            h->late_slices++;
        if (-ahead > h->worst_lag_s) {
            h->worst_lag_s = -ahead;
            h->worst_lag_at_s = simulated;
        }
    }
}

/* Keeps a cycle timer pending so a sleeping AVR wakes the loop every slice
 * (simavr jumps over sleep to the next timer). A reset clears all timers,
 * so it is re-armed from the loop. */
static avr_cycle_count_t slice_alarm(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)avr;
    (void)param;
    return when + SLICE_CYCLES;
}

static void service_slice(struct harness *h)
{
    read_from_host(h);
    feed_avr(h);
    /* Logs first: a host that has read a reply finds every edge before it in EDGES.csv. */
    fflush(h->edges);
    if (h->uart_log)
        fflush(h->uart_log);
    write_to_host(h);
    pace_to_wall_clock(h);
    if (!avr_cycle_timer_status(h->avr, slice_alarm, h))
        avr_cycle_timer_register(h->avr, SLICE_CYCLES, slice_alarm, h);
    h->next_slice = h->avr->cycle + SLICE_CYCLES;
}

/* ----------------------------------------------------------------- setup */

static int open_pty(struct harness *h)
{
    h->pty_master = posix_openpt(O_RDWR | O_NOCTTY);
    if (h->pty_master < 0 || grantpt(h->pty_master) || unlockpt(h->pty_master))
        return -1;
    const char *path = ptsname(h->pty_master);
    if (!path)
        return -1;
    /* Held open here too, so the line is not hung up whenever the host closes it. */
    h->pty_slave = open(path, O_RDWR | O_NOCTTY);
    if (h->pty_slave < 0)
        return -1;
    struct termios raw;
    if (tcgetattr(h->pty_slave, &raw))
        return -1;
    cfmakeraw(&raw);
    if (tcsetattr(h->pty_slave, TCSANOW, &raw))
        return -1;
    fcntl(h->pty_master, F_SETFL, fcntl(h->pty_master, F_GETFL) | O_NONBLOCK);
    printf("%s\n", path);
    fflush(stdout);
    return 0;
}

static avr_t *load_avr(const char *elf_path)
{
    elf_firmware_t firmware;
    memset(&firmware, 0, sizeof firmware);
    if (elf_read_firmware(elf_path, &firmware)) {
        fprintf(stderr, "rig-sim: cannot read %s\n", elf_path);
        return NULL;
    }
    avr_t *avr = avr_make_mcu_by_name(firmware.mmcu[0] ? firmware.mmcu : "atmega328p");
    if (!avr) {
        fprintf(stderr, "rig-sim: simavr knows no %s\n", firmware.mmcu);
        return NULL;
    }
    avr_init(avr);
    avr_load_firmware(avr, &firmware);
    avr->frequency = CPU_HZ;
    avr->log = LOG_WARNING;
    avr->sleep = no_sleep;
    return avr;
}

static void connect_io(struct harness *h)
{
    avr_t *avr = h->avr;
    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    /* No console echo of the binary protocol, no usleep when the firmware polls. */
    flags &= ~(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);

    h->uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), on_uart_tx, h);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), on_uart_xon, h);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), on_uart_xoff, h);
    for (int pin = 0; pin < 2; pin++) {
        h->pin_level[pin] = -1;
        h->pins[pin].harness = h;
        h->pins[pin].pin = pin;
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), IOPORT_IRQ_PIN0 + pin), on_pin,
                                &h->pins[pin]);
    }
}

static void install_signal_handlers(void)
{
    struct sigaction action;
    memset(&action, 0, sizeof action);
    action.sa_handler = on_stop_signal; /* no SA_RESTART: a pending nap ends at once */
    sigaction(SIGTERM, &action, NULL);
    sigaction(SIGINT, &action, NULL);
    signal(SIGPIPE, SIG_IGN);
}

static int usage(void)
{
    fprintf(stderr, "usage: rig-sim [--uart-log FILE] FIRMWARE.elf EDGES.csv\n");
    return 2;
}

int main(int argc, char **argv)
{
    struct harness h;
    memset(&h, 0, sizeof h);
    const char *uart_log_path = NULL;
    int arg = 1;
    if (arg + 1 < argc && !strcmp(argv[arg], "--uart-log")) {
        uart_log_path = argv[arg + 1];
        arg += 2;
    }
    if (argc - arg != 2)
        return usage();

    avr_global_logger_set(quiet_logger);
    h.avr = load_avr(argv[arg]);
    if (!h.avr)
        return 1;
    h.edges = fopen(argv[arg + 1], "w");
    if (!h.edges) {
        perror(argv[arg + 1]);
        return 1;
    }
    fprintf(h.edges, "cycle,pin,level\n");
    if (uart_log_path) {
        h.uart_log = fopen(uart_log_path, "w");
        if (!h.uart_log) {
            perror(uart_log_path);
            return 1;
        }
        fprintf(h.uart_log, "cycle,dir,byte\n");
    }
    connect_io(&h);
    install_signal_handlers();
    if (open_pty(&h)) {
        perror("rig-sim: pty");
        return 1;
    }

    clock_gettime(CLOCK_MONOTONIC, &h.wall_start);
    h.cycle_start = h.avr->cycle;
    service_slice(&h);
    int state = cpu_Running;
    h.lowest_sp = h.avr->ramend;
    while (!stop_requested && state != cpu_Done && state != cpu_Crashed) {
        state = avr_run(h.avr);
        uint16_t sp = h.avr->data[R_SPL] | (h.avr->data[R_SPH] << 8);
        if (sp < h.lowest_sp)
            h.lowest_sp = sp;
        if (h.avr->cycle >= h.next_slice)
            service_slice(&h);
    }

    write_to_host(&h);
    fclose(h.edges);
    if (h.uart_log)
        fclose(h.uart_log);
    struct timespec end;
    clock_gettime(CLOCK_MONOTONIC, &end);
    fprintf(stderr,
            "rig-sim: %.3f s simulated in %.3f s; worst lag behind the wall clock %.1f ms (at %.3f s), "
            "%lu of %llu slices over 10 ms late; stack peak %u bytes%s\n",
            (double)(h.avr->cycle - h.cycle_start) / (double)CPU_HZ, seconds_between(&h.wall_start, &end),
            h.worst_lag_s * 1e3, h.worst_lag_at_s, h.late_slices,
            (unsigned long long)((h.avr->cycle - h.cycle_start) / SLICE_CYCLES),
            (unsigned)(h.avr->ramend - h.lowest_sp), state == cpu_Crashed ? ", firmware crashed" : "");
    return state == cpu_Crashed ? 1 : 0;
}
