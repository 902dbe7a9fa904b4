/*
 * xstate_probe.c -- exercises tools/uml/xstate_shim.c the way linux.uml uses ptrace.
 *
 *   xstate_probe LEN
 *
 * Forks a stopped child, reads its XSAVE area with PTRACE_GETREGSET(NT_X86_XSTATE), writes a
 * pattern into XMM0 (FXSAVE legacy region, bytes 160..175), writes the area back with
 * PTRACE_SETREGSET using a buffer of LEN bytes (not the host size), reads it again and checks
 * the pattern.  Prints "host=<bytes> set=<0|errno> xmm0=<ok|bad>" and exits 0 when the set
 * succeeded and the pattern survived, 1 when the set failed, 3 on a setup error.
 */
#define _GNU_SOURCE
#include <cpuid.h>
#include <elf.h>
#include <errno.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/uio.h>
#include <sys/wait.h>
#include <unistd.h>

#define XMM0_OFFSET 160

int main(int argc, char **argv) {
    unsigned int a, b, c, d;
    if (argc != 2 || !__get_cpuid_count(0xd, 0, &a, &b, &c, &d))
        return 3;
    size_t host = b, len = strtoul(argv[1], NULL, 10);
    size_t cap = (host > len ? host : len) + 64;
    unsigned char *area = aligned_alloc(64, (cap + 63) / 64 * 64);
    if (area == NULL)
        return 3;
    pid_t child = fork();
    if (child == 0) {
        ptrace(PTRACE_TRACEME, 0, NULL, NULL);
        raise(SIGSTOP);
        _exit(0);
    }
    int st;
    waitpid(child, &st, 0);
    memset(area, 0, cap);
    struct iovec iov = {area, host};
    if (ptrace(PTRACE_GETREGSET, child, (void *)NT_X86_XSTATE, &iov) != 0)
        return 3;
    for (int i = 0; i < 16; i++)
        area[XMM0_OFFSET + i] = (unsigned char)(0xA0 + i);
    iov.iov_len = len;
    long rc = ptrace(PTRACE_SETREGSET, child, (void *)NT_X86_XSTATE, &iov);
    int set_errno = rc == 0 ? 0 : errno;
    memset(area, 0, cap);
    iov.iov_len = host;
    ptrace(PTRACE_GETREGSET, child, (void *)NT_X86_XSTATE, &iov);
    int ok = 1;
    for (int i = 0; i < 16; i++)
        ok &= area[XMM0_OFFSET + i] == (unsigned char)(0xA0 + i);
    kill(child, SIGKILL);
    waitpid(child, &st, 0);
    printf("host=%zu set=%d xmm0=%s\n", host, set_errno, ok ? "ok" : "bad");
    return set_errno != 0 ? 1 : (ok ? 0 : 1);
}
