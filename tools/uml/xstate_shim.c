/*
 * xstate_shim.c -- LD_PRELOAD shim that lets User-Mode Linux run on hosts whose XSAVE area is
 * not the size UML was built for.
 *
 * Why: UML keeps each guest process's FPU/SSE/AVX state itself and restores it into the host
 * process with ptrace(PTRACE_SETREGSET, pid, NT_X86_XSTATE, &iov).  The host kernel
 * (arch/x86/kernel/fpu/regset.c, xstateregs_set) accepts only a buffer of exactly the size of
 * the host's XSAVE area -- CPUID leaf 0xD, sub-leaf 0, EBX: the size for the features enabled
 * in XCR0 -- and returns EFAULT otherwise.  Debian bookworm's linux.uml assumes a fixed size, so
 * on a host with a larger area (Intel AMX: 11008 bytes) every context switch fails and the
 * guest dies with "userspace - ptrace set fp regs failed, errno = 14".
 *
 * What: every PTRACE_SETREGSET/NT_X86_XSTATE call whose length differs from the host size is
 * re-issued with a buffer of exactly the host size: the caller's bytes, then zeros (or the
 * caller's bytes cut to the host size).  This is safe because the XSAVE standard format places
 * each component at a fixed offset; the bytes past UML's size belong to components UML does
 * not know, and their bits in the header's XSTATE_BV are clear (UML got the header from the
 * host), so the kernel loads them in their initial state.  Truncation only drops bytes the host
 * has no component for.  All other ptrace requests pass through unchanged.
 *
 * Build:  gcc -O2 -shared -fPIC -o xstate_shim.so xstate_shim.c -ldl
 * Use:    LD_PRELOAD=$PWD/xstate_shim.so linux.uml ...
 * Debug:  CARSLAM_XSTATE_SHIM_DEBUG=1 prints the host size at start and how many calls were
 *         resized at exit (on stderr).
 *
 * Reference: Intel SDM vol. 1, ch. 13 "Managing state using the XSAVE feature set" (standard
 * format, XSTATE_BV); Linux arch/x86/kernel/fpu/regset.c.
 */
#define _GNU_SOURCE
#include <cpuid.h>
#include <dlfcn.h>
#include <elf.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>
#include <unistd.h>

typedef long (*ptrace_func)(enum __ptrace_request, pid_t, void *, void *);

static ptrace_func next_ptrace;
static size_t host_xstate_bytes; /* 0: unknown, shim stays passive */
static unsigned long resized_calls;
static int debug;
static __thread unsigned char *scratch; /* one host-sized buffer per thread, 64-byte aligned */

static void report(void) {
    fprintf(stderr, "xstate_shim: %lu PTRACE_SETREGSET(NT_X86_XSTATE) calls resized to %zu bytes\n",
            resized_calls, host_xstate_bytes);
}

__attribute__((constructor)) static void shim_init(void) {
    unsigned int eax, ebx, ecx, edx;
    next_ptrace = (ptrace_func)dlsym(RTLD_NEXT, "ptrace");
    if (__get_cpuid_count(0xd, 0, &eax, &ebx, &ecx, &edx) && ebx >= 512 + 64)
        host_xstate_bytes = ebx; /* legacy region (512) + header (64) at least */
    debug = getenv("CARSLAM_XSTATE_SHIM_DEBUG") != NULL;
    if (debug) {
        fprintf(stderr, "xstate_shim: host XSAVE area %zu bytes\n", host_xstate_bytes);
        atexit(report);
    }
}

static long resized_setregset(pid_t pid, void *note, const struct iovec *iov) {
    if (scratch == NULL && posix_memalign((void **)&scratch, 64, host_xstate_bytes) != 0) {
        scratch = NULL;
        return next_ptrace(PTRACE_SETREGSET, pid, note, (void *)iov);
    }
    size_t keep = iov->iov_len < host_xstate_bytes ? iov->iov_len : host_xstate_bytes;
    memcpy(scratch, iov->iov_base, keep);
    memset(scratch + keep, 0, host_xstate_bytes - keep);
    struct iovec exact = {.iov_base = scratch, .iov_len = host_xstate_bytes};
    resized_calls++;
    return next_ptrace(PTRACE_SETREGSET, pid, note, &exact);
}

/* glibc declares ptrace(enum __ptrace_request, ...): pid, addr and data follow. */
long ptrace(enum __ptrace_request request, ...) {
    va_list ap;
    va_start(ap, request);
    pid_t pid = va_arg(ap, pid_t);
    void *addr = va_arg(ap, void *);
    void *data = va_arg(ap, void *);
    va_end(ap);
    if (next_ptrace == NULL)
        next_ptrace = (ptrace_func)dlsym(RTLD_NEXT, "ptrace");
    if (request == PTRACE_SETREGSET && (unsigned long)addr == NT_X86_XSTATE && data != NULL &&
        host_xstate_bytes != 0) {
        const struct iovec *iov = data;
        if (iov->iov_base != NULL && iov->iov_len != host_xstate_bytes)
            return resized_setregset(pid, addr, iov);
    }
    return next_ptrace(request, pid, addr, data);
}
