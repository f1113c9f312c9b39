/* tf_test.h - a unit-test "framework" in 30 lines: CHECK records failures and goes on. */
#ifndef TF_TEST_H
#define TF_TEST_H
#include <stdio.h>

extern int tf_test_failures;
extern int tf_test_checks;

#define CHECK(cond)                                                                  \
    do {                                                                             \
        tf_test_checks++;                                                            \
        if (!(cond)) {                                                               \
            tf_test_failures++;                                                      \
            fprintf(stderr, "%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond); \
        }                                                                            \
    } while (0)

#define CHECK_EQ(a, b)                                                                        \
    do {                                                                                      \
        long long _a = (long long)(a), _b = (long long)(b);                                   \
        tf_test_checks++;                                                                     \
        if (_a != _b) {                                                                       \
            tf_test_failures++;                                                               \
            fprintf(stderr, "%s:%d: CHECK_EQ failed: %s == %lld, %s == %lld\n", __FILE__, __LINE__, \
                    #a, _a, #b, _b);                                                          \
        }                                                                                     \
    } while (0)

#define RUN(test)                                  \
    do {                                           \
        int _before = tf_test_failures;            \
        test();                                    \
        printf("%-40s %s\n", #test, tf_test_failures == _before ? "ok" : "FAIL"); \
    } while (0)

#endif
