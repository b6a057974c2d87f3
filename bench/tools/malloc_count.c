/*
 * malloc_count: an LD_PRELOAD library that counts heap allocations per
 * thread, seen from outside the Rust program (every path of Rust's System
 * allocator ends in one of these functions).
 *
 * Used by `reach-bench latency` to check reachd's loop thread from outside:
 * MALLOC_COUNT_OUT names a file; each SIGUSR2 appends one snapshot,
 * "snapshot N" then "tid count" per thread seen so far, written with
 * write(2) only (async-signal-safe). Allocation is forwarded to glibc's
 * __libc_* entry points, so no dlsym bootstrap is needed.
 */
#define _GNU_SOURCE
#include <fcntl.h>
#include <signal.h>
#include <stdatomic.h>
#include <stddef.h>
#include <stdlib.h>
#include <string.h>
#include <sys/syscall.h>
#include <unistd.h>

extern void *__libc_malloc(size_t);
extern void *__libc_calloc(size_t, size_t);
extern void *__libc_realloc(void *, size_t);
extern void *__libc_memalign(size_t, size_t);

#define SLOTS 512
static _Atomic int slot_tid[SLOTS];
static _Atomic unsigned long slot_count[SLOTS];
static _Atomic int slots_used;
static __thread int my_slot = -1;
static int out_fd = -1;
static _Atomic unsigned long snapshots;

static void count(void) {
    if (my_slot < 0) {
        int s = atomic_fetch_add(&slots_used, 1);
        if (s >= SLOTS) {
            my_slot = SLOTS; /* table full: not counted */
            return;
        }
        atomic_store(&slot_tid[s], (int)syscall(SYS_gettid));
        my_slot = s;
    }
    if (my_slot < SLOTS)
        atomic_fetch_add_explicit(&slot_count[my_slot], 1, memory_order_relaxed);
}

void *malloc(size_t n) { count(); return __libc_malloc(n); }
void *calloc(size_t a, size_t b) { count(); return __libc_calloc(a, b); }
void *realloc(void *p, size_t n) { count(); return __libc_realloc(p, n); }
void *memalign(size_t a, size_t n) { count(); return __libc_memalign(a, n); }
void *aligned_alloc(size_t a, size_t n) { count(); return __libc_memalign(a, n); }
int posix_memalign(void **out, size_t a, size_t n) {
    count();
    void *p = __libc_memalign(a, n);
    if (!p) return 12; /* ENOMEM */
    *out = p;
    return 0;
}

static size_t put_u(char *buf, unsigned long v) {
    char tmp[24];
    size_t n = 0;
    do { tmp[n++] = (char)('0' + v % 10); v /= 10; } while (v);
    for (size_t i = 0; i < n; i++) buf[i] = tmp[n - 1 - i];
    return n;
}

static void snapshot(int sig) {
    (void)sig;
    if (out_fd < 0) return;
    char line[64];
    size_t n = 0;
    memcpy(line, "snapshot ", 9); n = 9;
    n += put_u(line + n, atomic_fetch_add(&snapshots, 1));
    line[n++] = '\n';
    (void)!write(out_fd, line, n);
    int used = atomic_load(&slots_used);
    if (used > SLOTS) used = SLOTS;
    for (int i = 0; i < used; i++) {
        n = put_u(line, (unsigned long)atomic_load(&slot_tid[i]));
        line[n++] = ' ';
        n += put_u(line + n, atomic_load(&slot_count[i]));
        line[n++] = '\n';
        (void)!write(out_fd, line, n);
    }
}

__attribute__((constructor)) static void init(void) {
    const char *path = getenv("MALLOC_COUNT_OUT");
    if (!path) return;
    out_fd = open(path, O_WRONLY | O_CREAT | O_APPEND | O_CLOEXEC, 0600);
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = snapshot;
    sa.sa_flags = SA_RESTART;
    sigaction(SIGUSR2, &sa, NULL);
}
